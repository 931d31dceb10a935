"""Loading body models: the built-in default body, SMPL ``.npz`` (smplx-style keys) and
SMPL ``.pkl`` files.

The official SMPL ``.pkl`` files pickle chumpy objects and scipy sparse matrices. They are
read here WITHOUT chumpy, through a restricted unpickler that admits only the few classes such
files contain (numpy arrays, scipy sparse matrices, chumpy arrays as plain data). User data
(scans, fits, poses) is never unpickled anywhere in the project.
"""

from __future__ import annotations

import _compat_pickle
import io
import pickle
import zipfile
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.body.joints import SMPL_JOINT_NAMES
from fite_core.body.model import BodyModel
from fite_core.body.shape_space import ShapeSpace
from fite_core.errors import InvalidInputError

DEFAULT_BODY = "default"
BODY_SUFFIXES = (".npz", ".pkl")
_ACCEPTED = "'default' (the built-in body), an SMPL/smplx-style .npz, or an official SMPL .pkl model file"


def default_body_path() -> Path:
    """Path of the built-in default body asset."""
    return Path(str(resources.files("fite_core.body") / "assets" / "default_body.npz"))


def load_body(spec: str | Path = DEFAULT_BODY) -> BodyModel:
    """Load a body model: ``"default"`` or a path to an ``.npz`` / ``.pkl`` model file."""
    if str(spec) == DEFAULT_BODY:
        body = load_body_npz(default_body_path())
        return body
    path = Path(spec)
    if not path.is_file():
        raise InvalidInputError(f"body model file {str(path)!r} does not exist", _ACCEPTED)
    if path.suffix == ".npz":
        return load_body_npz(path)
    if path.suffix == ".pkl":
        return load_body_pkl(path)
    raise InvalidInputError(f"unknown body model file type {path.suffix!r}", _ACCEPTED, source=str(path))


def _parents_from_kintree(kintree: np.ndarray) -> np.ndarray:
    parents = np.asarray(kintree)[0].astype(np.int64)
    parents[0] = -1  # official files store 2**32 - 1 for the root
    return parents


def _dense(a: Any) -> np.ndarray:
    if hasattr(a, "toarray"):
        return np.asarray(a.toarray())
    return np.asarray(a)


def body_from_arrays(arrays: dict[str, Any], source: str, name: str | None = None) -> BodyModel:
    """Build a :class:`BodyModel` from smplx-style keys; raises a clear error on missing keys."""
    required = ("v_template", "f", "weights", "kintree_table")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise InvalidInputError(
            f"body model lacks the keys {missing}",
            "keys v_template, f, weights, kintree_table, plus J or J_regressor",
            source=source,
        )
    verts = np.asarray(_dense(arrays["v_template"]), dtype=np.float64)
    regressor = _dense(arrays["J_regressor"]).astype(np.float64) if "J_regressor" in arrays else None
    if "J" in arrays:
        joints = np.asarray(_dense(arrays["J"]), dtype=np.float64)
    elif regressor is not None:
        joints = regressor @ verts
    else:
        raise InvalidInputError("body model has neither J nor J_regressor", "one of them", source=source)
    parents = _parents_from_kintree(arrays["kintree_table"])
    if "joint_names" in arrays:
        names = tuple(str(n) for n in np.asarray(arrays["joint_names"]).tolist())
    elif len(parents) == len(SMPL_JOINT_NAMES):
        names = SMPL_JOINT_NAMES
    else:
        names = tuple(f"joint_{i}" for i in range(len(parents)))
    shape_dirs = np.asarray(_dense(arrays["shapedirs"]), dtype=np.float64) if "shapedirs" in arrays else None
    pose_dirs = np.asarray(_dense(arrays["posedirs"]), dtype=np.float64) if "posedirs" in arrays else None
    if name is None:
        name = str(np.asarray(arrays["name"])) if "name" in arrays else Path(source).stem
    try:
        return BodyModel(
            vertices=verts,
            faces=np.asarray(_dense(arrays["f"]), dtype=np.int64),
            weights=np.asarray(_dense(arrays["weights"]), dtype=np.float64),
            joints=joints,
            parents=parents,
            joint_names=names,
            shape_dirs=shape_dirs,
            pose_dirs=pose_dirs,
            joint_regressor=regressor,
            name=name,
            shape_space=ShapeSpace.from_arrays(arrays),
        )
    except InvalidInputError as err:
        raise err.with_source(source) from None


def load_body_npz(path: str | Path) -> BodyModel:
    """Load an ``.npz`` body model (smplx-style keys; no pickled objects allowed)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise InvalidInputError(f"cannot read as npz ({err})", _ACCEPTED, source=str(path)) from None
    return body_from_arrays(arrays, str(path))


# ---------------------------------------------------------------------------- pickle
class _ChumpyArray:
    """Stands in for chumpy objects: keeps their pickled state, exposes the array ``x``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._state: Any = None

    def __setstate__(self, state: Any) -> None:
        self._state = state

    def to_array(self) -> np.ndarray:
        state = self._state
        if isinstance(state, tuple):  # (dict, slots) form
            state = state[0]
        if isinstance(state, dict):
            if "x" in state:
                return np.asarray(state["x"])
            for value in state.values():
                if isinstance(value, np.ndarray):
                    return value
        raise InvalidInputError("a chumpy object in the pickle holds no array", "SMPL model files")


def _numpy_reconstruct() -> Any:
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
    return _reconstruct


def _numpy_scalar() -> Any:
    try:
        from numpy._core.multiarray import scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    return scalar


def _sparse(kind: str) -> Any:
    import scipy.sparse

    return getattr(scipy.sparse, kind)


_ALLOWED: dict[tuple[str, str], Any] = {
    ("copyreg", "_reconstructor"): lambda: __import__("copyreg")._reconstructor,
    ("builtins", "object"): lambda: object,
    ("builtins", "set"): lambda: set,
    ("builtins", "frozenset"): lambda: frozenset,
    # protocol-2 pickles written by Python 3 encode bytes with _codecs.encode(str, "latin1")
    ("_codecs", "encode"): lambda: __import__("_codecs").encode,
    ("numpy", "ndarray"): lambda: np.ndarray,
    ("numpy", "dtype"): lambda: np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _numpy_reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _numpy_reconstruct,
    ("numpy.core.multiarray", "scalar"): _numpy_scalar,
    ("numpy._core.multiarray", "scalar"): _numpy_scalar,
}
for _mod in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csr", "scipy.sparse._csr"):
    for _kind in ("csc_matrix", "csr_matrix"):
        _ALLOWED[(_mod, _kind)] = lambda k=_kind: _sparse(k)


class _SMPLUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        # Python 2 pickles (the official files) name modules the Python 2 way.
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if module.split(".")[0] == "chumpy":
            return _ChumpyArray
        factory = _ALLOWED.get((module, name))
        if factory is None:
            raise InvalidInputError(
                f"refusing to unpickle {module}.{name}",
                "only official SMPL model pickles (numpy arrays, scipy sparse matrices, chumpy arrays)",
            )
        return factory()


def _unwrap_chumpy(value: Any) -> Any:
    return value.to_array() if isinstance(value, _ChumpyArray) else value


def load_body_pkl(path: str | Path) -> BodyModel:
    """Load an official SMPL ``.pkl`` model without chumpy (restricted unpickler)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        data = _SMPLUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except InvalidInputError as err:
        raise err.with_source(str(path)) from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, OSError) as err:
        raise InvalidInputError(f"cannot read as an SMPL pickle ({err})", _ACCEPTED, source=str(path)) from None
    if not isinstance(data, dict):
        raise InvalidInputError(f"pickle holds a {type(data).__name__}", "a dict of SMPL arrays", source=str(path))
    arrays = {str(k): _unwrap_chumpy(v) for k, v in data.items()}
    return body_from_arrays(arrays, str(path))
