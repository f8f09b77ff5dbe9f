"""A tuning run's state on disk: arrays and plain data, never pickle.

One ``.npz`` file (``numpy.load(allow_pickle=False)``): the state's arrays under
dotted names and, under ``meta``, a JSON document (the format's name and version,
which method wrote it, its step counts and the random streams' states). Loading
checks it leaf by leaf against the state a fresh run of the same configuration
starts from (``like``), as equinox's ``tree_deserialise_leaves`` checks against its
template: the same names, shapes and kinds of number, or a one-line refusal. So a
checkpoint from a shared run folder can hold numbers, not code.

CMA-ES's strategy is not stored: a ``SearchState`` keeps every step's candidates and
losses (``asked``), and loading tells them again to the fresh strategy in ``like``,
whose random stream is seeded (``tuning._Randn``); each step's candidates must come
out as stored, or the file is refused.
"""

from __future__ import annotations

import copy
import json
import os
import zipfile

import jax
import numpy as np

from ..validation import DSUDEInputError
from .tuning import HybridState, SearchState, Tuner, TuneState

FORMAT = "dsude_jax tuning checkpoint"
VERSION = 1


def save(path: str, state) -> None:
    """Write any tuning method's state (``Tuner``, ``CMASearch``, ``RandomSearch``,
    ``HybridSearch``) to ``path``, atomically (the gradient steps' cache is left out)."""
    arrays = {}
    meta = {"format": FORMAT, "version": VERSION, "state": _encode(state, arrays, "state")}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load(path: str, like, method):
    """The state ``save`` wrote to ``path``. ``like``: the state ``method.init`` gives for this
    configuration (its structure, shapes and CMA strategy are the template); ``method``: the
    tuning method (its ``Tuner`` gives the gradient phase's optimizer structure)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as e:
        why = "it holds pickled objects, which are never loaded" if "pickle" in str(e) else _why(e)
        raise DSUDEInputError(f"{path}: not a tune.py checkpoint ({why})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DSUDEInputError(f"{path}: not a tune.py checkpoint (no {FORMAT!r} header)")
    if meta.get("version") != VERSION:
        got = meta.get("version")
        raise DSUDEInputError(f"{path}: checkpoint format version {got!r}; this dsude_jax reads version {VERSION}")
    reader = _Reader(path, arrays)
    tuner = method if isinstance(method, Tuner) else method.tuner
    try:
        state = _decode(meta["state"], like, tuner, reader, "state")
    except (KeyError, TypeError, ValueError) as e:
        raise DSUDEInputError(f"{path}: checkpoint does not match this configuration ({_why(e)})") from None
    if reader.unread():
        extra = sorted(reader.unread())[:3]
        raise DSUDEInputError(f"{path}: checkpoint has fields this configuration does not: {extra}")
    return state


def _why(e) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


# ------------------------------------------------------------------ encoding


def _kind(s) -> str:
    if isinstance(s, TuneState):
        return "gradient"
    if isinstance(s, HybridState):
        return "hybrid"
    if isinstance(s, SearchState):
        return "cma" if not isinstance(s.sampler, tuple) else "random"
    raise TypeError(f"not a tuning state: {type(s).__name__}")


def _put_leaves(tree, arrays: dict, name: str) -> None:
    for i, x in enumerate(jax.tree_util.tree_leaves(tree)):
        arrays[f"{name}.{i}"] = np.asarray(x)


def _encode(s, arrays: dict, name: str) -> dict:
    kind = _kind(s)
    if kind == "gradient":
        _put_leaves(s._replace(at_z=None), arrays, name)
        return {"kind": kind, "starts": len(s.lr_scale)}
    if kind == "hybrid":
        grad = None if s.grad is None else _encode(s.grad, arrays, name + ".grad")
        return {"kind": kind, "step": s.step, "search": _encode(s.search, arrays, name + ".search"), "grad": grad}
    d = {"kind": kind, "step": s.step, "top": len(s.top)}
    _put_leaves(s.best_z, arrays, name + ".best_z")
    arrays[name + ".best_loss"] = np.asarray(s.best_loss)
    arrays[name + ".free"], arrays[name + ".fixed"] = np.asarray(s.free), np.asarray(s.fixed)
    arrays[name + ".top_loss"] = np.array([t[0] for t in s.top], np.float64)
    n = len(s.free)
    arrays[name + ".top_z"] = np.array([t[1] for t in s.top], np.float64).reshape(len(s.top), n)
    if kind == "cma":
        X = [X for X, _ in s.asked] or np.zeros((0, 0, n))
        arrays[name + ".asked_z"] = np.asarray(X, np.float64)
        arrays[name + ".asked_loss"] = np.asarray([L for _, L in s.asked] or np.zeros((0, 0)), np.float64)
    else:
        centre, rng = s.sampler
        arrays[name + ".centre"] = np.asarray(centre)
        d["rng"] = rng.bit_generator.state
    return d


# ------------------------------------------------------------------ decoding


class _Reader:
    """The file's arrays, each taken once and checked against its template."""

    def __init__(self, path: str, arrays: dict):
        self.path, self.arrays, self.taken = path, arrays, set()

    def unread(self) -> set:
        return set(self.arrays) - self.taken

    def take(self, key: str, shape=None, kinds: str = "") -> np.ndarray:
        """Array ``key``, of ``shape`` (None: any) and a dtype of one of ``kinds`` (numpy's
        kind letters; "": any)."""
        if key not in self.arrays:
            raise DSUDEInputError(f"{self.path}: checkpoint lacks field {key}")
        x = self.arrays[key]
        self.taken.add(key)
        if shape is not None and tuple(x.shape) != tuple(shape):
            raise DSUDEInputError(f"{self.path}: checkpoint field {key} has shape {x.shape}, expected {tuple(shape)}")
        if kinds and x.dtype.kind not in kinds:
            raise DSUDEInputError(f"{self.path}: checkpoint field {key} holds {x.dtype}, not a number of this kind")
        return x

    def leaves_like(self, template, name: str):
        """``template``'s tree with leaf i read from ``name.i``: its shape, its kind of number."""
        leaves, treedef = jax.tree_util.tree_flatten(template)
        out = [self.take(f"{name}.{i}", np.shape(t), _kinds(t)) for i, t in enumerate(leaves)]
        return jax.tree_util.tree_unflatten(treedef, out)


def _kinds(t) -> str:
    """The numpy kind letters a value may take where the template leaf ``t`` is."""
    kind = np.dtype(t.dtype if hasattr(t, "dtype") else np.asarray(t).dtype).kind
    return {"f": "f", "c": "c", "i": "iu", "u": "iu", "b": "b"}.get(kind, kind)


def _int(d: dict, key: str) -> int:
    v = d[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise ValueError(f"{key}: not a step count ({v!r})")
    return v


def _tune_state(leaves: TuneState) -> TuneState:
    """A TuneState as the Tuner holds one: jax arrays for what it differentiates, numpy for
    its bookkeeping, a Python int step."""
    as_jax = lambda t: jax.tree_util.tree_map(jax.numpy.asarray, t)  # noqa: E731
    return TuneState(
        as_jax(leaves.z), as_jax(leaves.opt_state), np.asarray(leaves.lr_scale), int(leaves.step),
        as_jax(leaves.best_z), np.asarray(leaves.best_loss),
    )  # fmt: skip


def _gradient_template(tuner: Tuner, z_like, S: int) -> TuneState:
    """The structure (shapes, dtypes) of a gradient run from S points like ``z_like``'s rows,
    without evaluating anything."""
    z = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((S, *np.shape(x)[1:]), np.asarray(x).dtype), z_like)
    return TuneState(z, jax.eval_shape(tuner.tx.init, z), np.ones(S), 0, z, np.ones(S))


def _decode(d: dict, like, tuner: Tuner, r: _Reader, name: str):
    kind = d["kind"]
    if kind != _kind(like):
        raise DSUDEInputError(f"{r.path}: checkpoint of method {kind!r}; this configuration runs {_kind(like)!r}")
    if kind == "gradient":
        if d["starts"] != len(like.lr_scale):
            S = len(like.lr_scale)
            raise DSUDEInputError(f"{r.path}: checkpoint has {d['starts']} starts; this configuration {S}")
        return _tune_state(r.leaves_like(like._replace(at_z=None), name))
    if kind == "hybrid":
        search = _decode(d["search"], like.search, tuner, r, name + ".search")
        grad = None
        if d["grad"] is not None:
            S = _int(d["grad"], "starts")
            if not 1 <= S <= max(len(search.top), 1):
                raise ValueError(f"gradient phase from {S} points, the search kept {len(search.top)}")
            template = _gradient_template(tuner, like.search.best_z, S)
            grad = _tune_state(r.leaves_like(template._replace(at_z=None), name + ".grad"))
        return HybridState(search, grad, _int(d, "step"))
    return _search_state(d, like, r, name)


def _search_state(d: dict, like: SearchState, r: _Reader, name: str) -> SearchState:
    n, step, k = len(like.free), _int(d, "step"), _int(d, "top")
    best_z = r.leaves_like(like.best_z, name + ".best_z")
    best_loss = r.take(name + ".best_loss", np.shape(like.best_loss), "f")
    free = r.take(name + ".free", (n,), "b")
    fixed = r.take(name + ".fixed", (n,), "f")
    if not (np.array_equal(free, like.free) and np.array_equal(fixed, like.fixed)):
        raise DSUDEInputError(f"{r.path}: checkpoint searches other gains than this configuration")
    top_loss = r.take(name + ".top_loss", (k,), "f")
    top_z = r.take(name + ".top_z", (k, n), "f")
    top = tuple((float(L), z) for L, z in zip(top_loss, top_z))
    s = like._replace(step=step, best_z=best_z, best_loss=best_loss, top=top, free=free, fixed=fixed)
    if _kind(like) == "random":
        centre = r.take(name + ".centre", np.shape(like.sampler[0]), "f")
        rng = copy.deepcopy(like.sampler[1])
        try:
            rng.bit_generator.state = d["rng"]
        except (TypeError, ValueError, KeyError) as e:
            raise DSUDEInputError(f"{r.path}: checkpoint's random stream is not this search's ({_why(e)})") from None
        return s._replace(sampler=(centre, rng))
    asked_z = r.take(name + ".asked_z", None, "f")
    asked_loss = r.take(name + ".asked_loss", None, "f")
    if asked_z.ndim != 3 or len(asked_z) != step or asked_z.shape[2] != n or asked_loss.shape != asked_z.shape[:2]:
        raise DSUDEInputError(f"{r.path}: checkpoint's CMA-ES history does not have {step} steps of {n} entries")
    es = copy.deepcopy(like.sampler)
    for X, L in zip(asked_z, asked_loss):
        if not np.array_equal(np.asarray(es.ask()), X):
            raise DSUDEInputError(
                f"{r.path}: checkpoint's CMA-ES history does not replay here (another cma version, or a modified file)"
            )
        es.tell(list(X), L.tolist())
    return s._replace(sampler=es, asked=tuple(zip(asked_z, asked_loss)))
