"""identify.py: an airframe file from a flight log (J, Ta, td, disturbance torques, with uncertainty).

Fits the simulator's plant and actuator (eqs. (1), (2), (5)), driven by the logged
commands, to the logged angles and rates (dsude_jax.studies.identify): J per
axis, the actuator lag Ta, the dead time td on its grid, the constant and
sinusoidal disturbance torques. The loop that flew the log may be any controller.

Examples:
  identify.py flight.csv --out my_quad.toml
  identify.py log.ulg --J 0.03 0.03 0.05 --out my_quad.toml   # PX4: commands are normalised
  identify.py 00000042.BIN --J 0.03 0.03 0.05 --out my_quad.toml   # ArduPilot: normalised too
  identify.py flight.csv --t0 12 --t1 60 --td-max 0.3 --out my_quad.toml

A CSV log has a header row: t [s], phi, theta, psi [rad], optional p, q, r
[rad/s], u_phi, u_theta, u_psi [N m], optional phi_d, theta_d, psi_d. A ULog
(.ulg, PX4) is read with pyulog: vehicle_attitude, the rates from
vehicle_angular_velocity (an older PX4's vehicle_attitude rates or
sensor_combined's gyro without it), and vehicle_torque_setpoint or
actuator_controls_0. A DataFlash log (.bin, ArduPilot) is read with pymavlink:
ATT's angles, RATE's rates and outputs. Both have normalised commands: give J
with --J, and the fit finds a torque scale per axis. Both are cut to their
longest airborne part (the land detector or flight events, else the thrust);
a log that never flew, whose commands never move, or that drops out with no
part long enough left is refused. A log's dropouts are cut around, and a
command log too slow for the dead-time grid widens td's interval; the notes
printed at the end say so. Where the residuals are not the sensors' noise, the
intervals come from the segments' spread, and a rate damping and a torque limit
per axis are fitted where they explain what the model lacks (--no-nuisances:
not).

Writes --out (the airframe file: tune.py --airframe, montecarlo.py --airframe),
and beside it STEM_fit.json (every estimate with its standard error, 95%
interval and whether the log determines it; the td profile) and STEM_fit.png
(measured against simulated). A parameter the log does not determine is said
so and its nominal value left to the paper's; its range to the defaults.
Exit codes: 0 done, 2 bad input (one line naming the file or option), 130
interrupted (a fit takes seconds to a minute: an interrupted one writes nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="identify.py", description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ap.add_argument("log", help="flight log: .csv (torques in N m), .ulg (PX4) or .bin (ArduPilot)")
    ap.add_argument("--out", default="airframe.toml", help="airframe file to write (default airframe.toml)")
    ap.add_argument("--name", help="the airframe's name (default: the log's file name)")
    ap.add_argument("--J", type=float, nargs=3, metavar=("JX", "JY", "JZ"), help="known inertia [kg m^2]; "
                    "needed for normalised commands (a ULog)")  # fmt: skip
    ap.add_argument("--t0", type=float, help="start of the part of the log to fit [s]")
    ap.add_argument("--t1", type=float, help="end of the part of the log to fit [s]")
    ap.add_argument("--td-step", type=float, default=5e-3, help="dead-time grid [s] (default 0.005)")
    ap.add_argument("--td-max", type=float, default=0.2, help="largest dead time scanned [s] (default 0.2)")
    ap.add_argument("--segment", type=float, default=1.0, help="multiple-shooting segment length [s] (default 1)")
    ap.add_argument("--dt", type=float, help="simulation step [s] (default: from the log's command rate)")
    ap.add_argument("--topic", help="ULog command topic (default vehicle_torque_setpoint, else actuator_controls_0)")
    ap.add_argument("--no-sinusoid", action="store_true", help="do not look for a sinusoidal torque")
    ap.add_argument(
        "--no-nuisances",
        action="store_true",
        help="where the residuals are not white, do not try a rate damping and a torque limit",
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def _check(args) -> None:
    from ..validation import DSUDEInputError

    def positive(name, v, top=None):
        if v is not None and not (v > 0 and (top is None or v <= top)):
            allowed = f"(0, {top:g}]" if top else "> 0"
            raise DSUDEInputError(f"--{name}: allowed {allowed}, got {v:g}")

    positive("td-step", args.td_step, 0.1)
    positive("td-max", args.td_max, 2.0)
    positive("segment", args.segment)
    positive("dt", args.dt, 0.02)
    if args.J is not None:
        for v in args.J:
            positive("J", v)
    if args.td_max < args.td_step:
        raise DSUDEInputError(f"--td-max {args.td_max:g} is below --td-step {args.td_step:g}")
    if args.t0 is not None and args.t1 is not None and args.t1 <= args.t0:
        raise DSUDEInputError(f"--t1 {args.t1:g} must be after --t0 {args.t0:g}")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise DSUDEInputError(f"--out {args.out}: folder {out_dir} does not exist")
    if not args.out.endswith(".toml"):
        raise DSUDEInputError(f"--out {args.out}: an airframe file ends in .toml")


def _write(args, fit, log) -> None:
    """The airframe file, its _fit.json and _fit.png, and the summary on stdout."""
    from dsude_jax import airframe as airframes
    from dsude_jax.studies import identify as idf

    name = args.name or os.path.splitext(os.path.basename(args.log))[0]
    tables, comments = idf.airframe_tables(fit, log, airframes.PAPER["airframe"], name, args.td_step)
    text = airframes.dumps(tables, comments)
    with open(args.out, "w") as f:
        f.write(text)
    airframes.load(args.out)  # what tune.py --airframe will read
    stem = os.path.splitext(args.out)[0]
    with open(stem + "_fit.json", "w") as f:
        json.dump(idf.to_json(fit), f, indent=1, default=float)
    idf.plot(fit, log, stem + "_fit.png")
    a, b = log.span
    print(f"log: {args.log}, {b - a:.1f} s, {'normalised commands' if log.normalised else 'torques in N m'}")
    print(f"fit: dt = {fit.dt:g} s, {fit.segments} segments of {fit.segment:g} s, {fit.iterations} iterations")
    print(fit.table())
    rms = ", ".join(f"{k} {' '.join(f'{v:.3g}' for v in vs)}" for k, vs in fit.rms.items())
    print(f"residual RMS [rad, rad/s]: {rms}")
    print(fit.residual_line())
    if fit.undetermined():
        print("not determined by this log: " + ", ".join(fit.undetermined()))
    if fit.sine and fit.not_detected() and fit.white:
        print("no sinusoidal torque detected on: " + ", ".join(fit.not_detected()))
    for n in fit.notes:
        print(f"note: {n}")
    print(f"wrote {args.out}, {stem}_fit.json, {stem}_fit.png")


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    import dsude_jax as dj
    from dsude_jax.validation import DSUDEInputError

    try:
        _check(args)
        from dsude_jax import flightlog

        log = flightlog.read(args.log, args.topic, args.t0, args.t1)
        if log.normalised and args.J is None:
            raise DSUDEInputError(
                f"{args.log}: the commands are normalised (-1..1), so J cannot be told from the torque scale; "
                "give J with --J JX JY JZ [kg m^2]"
            )
    except DSUDEInputError as e:
        print(f"identify.py: {e}", file=sys.stderr)
        return 2
    dj.runtime.configure(compilation_cache=True)
    from tqdm import tqdm

    from dsude_jax.studies import identify as idf

    bar = tqdm(disable=args.no_progress, desc="dead-time scan", unit="td")

    def progress(i, n):
        bar.total = n
        bar.update(i - bar.n)

    try:
        fit = idf.identify(
            log,
            dt=args.dt,
            segment=args.segment,
            td_step=args.td_step,
            td_max=args.td_max,
            sinusoid=not args.no_sinusoid,
            nuisances=not args.no_nuisances,
            J_known=args.J,
            progress=progress,
        )
    except DSUDEInputError as e:
        bar.close()
        print(f"identify.py: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        bar.close()
        print("identify.py: interrupted; nothing written", file=sys.stderr)
        return 130
    bar.close()
    _write(args, fit, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
