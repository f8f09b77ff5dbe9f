"""A tuning run's state on disk: arrays and plain data, never pickle.

One ``.npz`` file (``numpy.load(allow_pickle=False)``): the state's arrays under
dotted names and, under ``meta``, a JSON document (the format's name and version,
which method wrote it, its step counts and the random streams' states). Loading
checks it leaf by leaf against the state a fresh run of the same configuration
starts from (``like``), as equinox's ``tree_deserialise_leaves`` checks against its
template: the same names, shapes and kinds of number, or a one-line refusal. So a
checkpoint from a shared run folder can hold numbers, not code.

Every state is a PyTree of arrays (``studies.search``), stored leaf by leaf under its
path's name, one code path for every method. CMA-ES's strategy is not among them: its
state is every generation's candidates and values, which loading tells again to a fresh
strategy (``search.CMAES.strategy``); each generation's candidates must come out as
stored, or the file is refused.
"""

from __future__ import annotations

import json
import os
import zipfile

import jax
import numpy as np

from ..validation import DSUDEInputError
from . import search
from .tuning import HybridState, SearchState, Tuner, TuneState

FORMAT = "dsude_jax tuning checkpoint"
VERSION = 2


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
        state = method.restored(reader.leaves_like(_template(meta["state"], like, tuner, path), "state"), like)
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
        return {search.CMAESState: "cma", search.GaussianState: "random"}[type(s.sampler)]
    raise TypeError(f"not a tuning state: {type(s).__name__}")


def _leaves(tree, name: str) -> list:
    """(dotted name, leaf) of every leaf of ``tree``, named by its path (``state.grad.z.k1``)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(name + "".join(str(k) for k in path), leaf) for path, leaf in flat]


def _encode(s, arrays: dict, name: str) -> dict:
    kind = _kind(s)
    # the gradient steps' cache (at_z): the next step recomputes it
    if kind == "gradient":
        s = s._replace(at_z=None)
    elif kind == "hybrid" and s.grad is not None:
        s = s._replace(grad=s.grad._replace(at_z=None))
    for key, leaf in _leaves(s, name):
        arrays[key] = np.asarray(leaf)
    d = {"kind": kind}
    if kind == "hybrid":
        d["gradient_starts"] = None if s.grad is None else len(s.grad.lr_scale)
    return d


# ------------------------------------------------------------------ decoding


class _Reader:
    """The file's arrays, each taken once and checked against its template."""

    def __init__(self, path: str, arrays: dict):
        self.path, self.arrays, self.taken = path, arrays, set()

    def unread(self) -> set:
        return set(self.arrays) - self.taken

    def take(self, key: str, shape=None, kinds: str = "") -> np.ndarray:
        """Array ``key``, of ``shape`` (None: any; a leading None: any length there) and a
        dtype of one of ``kinds`` (numpy's kind letters; "": any)."""
        if key not in self.arrays:
            raise DSUDEInputError(f"{self.path}: checkpoint lacks field {key}")
        x = self.arrays[key]
        self.taken.add(key)
        if shape is not None and (x.ndim != len(shape) or any(a not in (b, None) for b, a in zip(x.shape, shape))):
            want = tuple("any" if a is None else a for a in shape)
            raise DSUDEInputError(f"{self.path}: checkpoint field {key} has shape {x.shape}, expected {want}")
        if kinds and x.dtype.kind not in kinds:
            raise DSUDEInputError(f"{self.path}: checkpoint field {key} holds {x.dtype}, not a number of this kind")
        return x

    def leaves_like(self, template, name: str):
        """``template``'s tree with each leaf read from the field of its name: its shape (a
        history, an empty leading axis in the template, any length there), its kind of number;
        a Python int (a step count) read back as one."""
        _, treedef = jax.tree_util.tree_flatten(template)
        out = []
        for key, t in _leaves(template, name):
            shape = np.shape(t)
            if len(shape) and shape[0] == 0:
                shape = (None, *shape[1:])
            x = self.take(key, shape, _kinds(t))
            out.append(_count(x, key) if isinstance(t, int) else x)
        return jax.tree_util.tree_unflatten(treedef, out)


def _kinds(t) -> str:
    """The numpy kind letters a value may take where the template leaf ``t`` is."""
    kind = np.dtype(t.dtype if hasattr(t, "dtype") else np.asarray(t).dtype).kind
    return {"f": "f", "c": "c", "i": "iu", "u": "iu", "b": "b"}.get(kind, kind)


def _count(x: np.ndarray, key: str) -> int:
    if x.shape != () or int(x) < 0:
        raise ValueError(f"{key}: not a step count ({x!r})")
    return int(x)


def _gradient_template(tuner: Tuner, z_like, S: int) -> TuneState:
    """The structure (shapes, dtypes) of a gradient run from S points like ``z_like``'s rows,
    without evaluating anything."""
    z = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((S, *np.shape(x)[1:]), np.asarray(x).dtype), z_like)
    return TuneState(z, jax.eval_shape(tuner.tx.init, z), np.ones(S), 0, z, np.ones(S))


def _template(d: dict, like, tuner: Tuner, path: str):
    """The state the file's leaves are read against: ``like``, and where a hybrid run had begun
    its gradient phase, that phase's structure from the points the search kept."""
    kind = d["kind"]
    if kind != _kind(like):
        raise DSUDEInputError(f"{path}: checkpoint of method {kind!r}; this configuration runs {_kind(like)!r}")
    if kind == "gradient":
        return like._replace(at_z=None)
    if kind == "hybrid" and d["gradient_starts"] is not None:
        S = d["gradient_starts"]
        if not (isinstance(S, int) and 1 <= S <= len(like.search.top_loss)):
            raise ValueError(f"gradient phase from {S!r} points, the search keeps {len(like.search.top_loss)}")
        return like._replace(grad=_gradient_template(tuner, like.search.best_z, S))
    return like
