"""Bounded reading of ``.npy`` / ``.npz`` files: declared sizes are checked before anything is allocated.

``numpy.load`` allocates whatever a ``.npy`` header declares (a 100-byte file can ask for terabytes) and
inflates zip members without a bound. These readers instead

- parse the ``.npy`` header first and refuse a declared size above ``limits.max_array_bytes``, larger
  than the bytes actually present (truncated), or a structured/void dtype;
- check each ``.npz`` member's uncompressed ``file_size`` (from the zip directory) before inflating it;
  zipfile never inflates past that size;
- read object arrays (VPR-Bench ground truth) with :class:`RestrictedUnpickler`, which builds only plain
  numpy arrays, simple dtypes, numeric scalars and lists; shapes are bounded and dtype ``__setstate__``
  tricks are refused. Python 2 pickles (VPR-Bench's published ``ground_truth_new.npy``: a ``str``
  typecode ``'b'`` and ``str`` array data) are read with ``encoding="latin1"``, as ``numpy.load`` does.

Every failure is an ``HbvprError`` naming the file (``what`` says what the file is for, e.g.
``"ground truth"``) and the reason.
"""

from __future__ import annotations

import io
import lzma
import math
import os
import pickle
import re
import struct
import tokenize
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from . import limits
from .errors import HbvprError, printable

_NPY_MAGIC = b"\x93NUMPY"
_CHUNK_BYTES = 16 << 20
_MAX_HEADER_BYTES = 1 << 16  # numpy writes headers of ~128 bytes; it refuses > 10,000 itself
_ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, OSError, NotImplementedError,
               RuntimeError, ValueError, struct.error)


def _fail(what: str, path, reason: str) -> HbvprError:
    return HbvprError(f"cannot read {what} {str(path)!r}: {reason}")


def _limit_text(nbytes: int) -> str:
    lim = limits.current().max_array_bytes
    return (f"{limits.format_bytes(nbytes)} declared, above the limit of {limits.format_bytes(lim)} "
            f"(max_array_bytes; --max-array-bytes or HBVPR_MAX_ARRAY_BYTES)")


def check_array_bytes(nbytes: int, what: str, path, detail: str = "") -> None:
    """Raise HbvprError unless ``nbytes`` fits ``limits.max_array_bytes``."""
    if nbytes > limits.current().max_array_bytes:
        raise _fail(what, path, f"{detail or 'the data'}: {_limit_text(nbytes)}")


def _read_header(fh, what: str, path, label: str = ""):
    """Parse a .npy header from ``fh``; return (shape, fortran_order, dtype).

    The header length is checked (at most ``_MAX_HEADER_BYTES``) before it is read: numpy would read
    up to 4 GiB for a version-2 header length.
    """
    try:
        version = np.lib.format.read_magic(fh)
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise ValueError(f"unsupported .npy version {version}")
        size_field = fh.read(2 if version == (1, 0) else 4)
        length = int.from_bytes(size_field, "little")
        if len(size_field) < (2 if version == (1, 0) else 4) or length > _MAX_HEADER_BYTES:
            raise ValueError(f"header length {length} (at most {_MAX_HEADER_BYTES})")
        header = io.BytesIO(size_field + fh.read(length))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy's "created on Python 2" note on old headers
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(header)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(header)
    except (ValueError, EOFError, OSError, SyntaxError, TypeError, struct.error, tokenize.TokenError) as exc:
        raise _fail(what, path, f"{label}not a valid .npy array ({_one_line(exc)})") from None
    if dtype.kind == "V" or dtype.fields is not None or dtype.subdtype is not None:
        raise _fail(what, path, f"{label}structured dtype {dtype} is not supported")
    return shape, fortran, dtype


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] if text else type(exc).__name__


def _declared_bytes(shape, dtype) -> int:
    return math.prod(int(s) for s in shape) * (8 if dtype.hasobject else dtype.itemsize)


def _read_data(fh, shape, fortran, dtype, available: int, what: str, path, label: str) -> np.ndarray:
    nbytes = _declared_bytes(shape, dtype)
    check_array_bytes(nbytes, what, path, label.rstrip(": "))
    if nbytes > available:
        raise _fail(what, path, f"{label}truncated: the header declares {nbytes} bytes of data, "
                                f"{max(available, 0)} are present")
    flat = np.empty(math.prod(shape), dtype)
    view = flat.view(np.uint8).reshape(-1)
    done = 0
    while done < nbytes:
        chunk = fh.read(min(_CHUNK_BYTES, nbytes - done))
        if not chunk:
            raise _fail(what, path, f"{label}truncated after {done} of {nbytes} data bytes")
        view[done:done + len(chunk)] = np.frombuffer(chunk, np.uint8)
        done += len(chunk)
    return flat.reshape(shape, order="F" if fortran else "C")


def _npy_header(fh, what: str, path):
    """Check an open ``.npy`` file's magic, parse its header; return (shape, fortran, dtype, bytes after it)."""
    size = os.fstat(fh.fileno()).st_size
    if fh.read(6) != _NPY_MAGIC:
        raise _fail(what, path, "not a .npy file (no NUMPY magic)")
    fh.seek(0)
    shape, fortran, dtype = _read_header(fh, what, path)
    return shape, fortran, dtype, size - fh.tell()


def read_npy(path, what: str, allow_object: bool = False) -> np.ndarray:
    """Read a ``.npy`` file with its declared size checked first; object arrays need ``allow_object``.

    Object arrays are unpickled by :class:`RestrictedUnpickler`. Raises HbvprError naming ``path``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            shape, fortran, dtype, available = _npy_header(fh, what, path)
            if not dtype.hasobject:
                return _read_data(fh, shape, fortran, dtype, available, what, path, "")
            if not allow_object:
                raise _fail(what, path, "holds Python objects (pickled data), which this reader refuses")
            check_array_bytes(available, what, path, "pickled object array")
            payload = fh.read()
    except OSError as exc:
        raise _fail(what, path, exc.strerror or _one_line(exc)) from None
    arr = unpickle_array(payload, what, path)
    if arr.shape != tuple(shape):
        raise _fail(what, path, f"pickled array has shape {list(arr.shape)}, the header says {list(shape)}")
    return arr


def memmap_npy(path, what: str) -> np.ndarray:
    """Map a ``.npy`` file read-only (``numpy.load(mmap_mode="r")``) after checking its header and size.

    For large score/descriptor files read in blocks; object arrays are refused. HbvprError naming ``path``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            shape, _fortran, dtype, available = _npy_header(fh, what, path)
        if dtype.hasobject:
            raise _fail(what, path, "holds Python objects (pickled data), which this reader refuses")
        nbytes = _declared_bytes(shape, dtype)
        if nbytes > available:
            raise _fail(what, path, f"truncated: the header declares {nbytes} bytes of data, "
                                    f"{available} are present")
        return np.load(path, allow_pickle=False, mmap_mode="r")
    except OSError as exc:
        raise _fail(what, path, exc.strerror or _one_line(exc)) from None
    except ValueError as exc:
        raise _fail(what, path, _one_line(exc)) from None


class NpzArchive:
    """A ``.npz`` (zip of ``.npy``) opened for bounded reading: ``files``, ``nbytes(name)``, ``read(name)``.

    Use as a context manager. Only members named ``*.npy`` are listed (without the suffix).
    """

    def __init__(self, path, what: str):
        self.path, self.what = Path(path), what
        try:
            with open(self.path, "rb") as fh:
                head = fh.read(6)
        except OSError as exc:
            raise _fail(what, path, exc.strerror or _one_line(exc)) from None
        if head == _NPY_MAGIC:
            raise _fail(what, path, "is a single .npy array, not a .npz archive (rename it to .npy)")
        try:
            self._zip = zipfile.ZipFile(self.path)
            self._infos = {i.filename[:-4]: i for i in self._zip.infolist() if i.filename.endswith(".npy")}
        except _ZIP_ERRORS as exc:
            raise _fail(what, path, f"not a valid .npz (zip) archive: {_one_line(exc)}") from None
        self.files = list(self._infos)

    def __enter__(self) -> "NpzArchive":
        return self

    def __exit__(self, *exc) -> None:
        self._zip.close()

    def listing(self) -> str:
        """Return the member names for an error message (printable, shortened), or ``"none"``."""
        return printable(", ".join(self.files), 200) if self.files else "none"

    def uncompressed_bytes(self) -> int:
        """Return the sum of the members' declared uncompressed sizes (from the zip directory)."""
        return sum(i.file_size for i in self._infos.values())

    def read(self, name: str) -> np.ndarray:
        """Read member ``name`` (no ``.npy`` suffix); its sizes are checked before it is inflated."""
        info = self._infos.get(name)
        label = f"member {name!r}: "
        if info is None:
            raise _fail(self.what, self.path, f"no array {name!r} (found: {self.listing()})")
        check_array_bytes(info.file_size, self.what, self.path, f"member {name!r}")
        try:
            with self._zip.open(info) as fh:
                shape, fortran, dtype = _read_header(fh, self.what, self.path, label)
                if dtype.hasobject:
                    raise _fail(self.what, self.path, f"{label}holds Python objects, which this reader refuses")
                arr = _read_data(fh, shape, fortran, dtype, info.file_size - fh.tell(), self.what,
                                 self.path, label)
                fh.read(1)  # reach the member's end so zipfile checks its CRC-32
        except HbvprError:
            raise
        except _ZIP_ERRORS as exc:
            raise _fail(self.what, self.path, f"{label}{_one_line(exc)}") from None
        return arr


# ---- restricted unpickling of object arrays ---------------------------------------------------------
_SIMPLE_DTYPE = re.compile(r"^[|<>=]?(b1|[iu][1248]|f[248]|O8?|\?)$")


def _safe_reconstruct(subtype, shape, typecode):
    if subtype is not np.ndarray:
        raise pickle.UnpicklingError(f"refusing to reconstruct {subtype!r}")
    if typecode not in (b"b", "b"):  # "b": a Python 2 str, as VPR-Bench's published files hold (latin1)
        raise pickle.UnpicklingError(f"malformed array typecode {typecode!r}")
    _check_shape(shape, 1)
    return np.ndarray.__new__(np.ndarray, shape, np.int8)


def _safe_dtype(spec, align=False, copy=True):
    if not isinstance(spec, str) or not _SIMPLE_DTYPE.match(spec):
        raise pickle.UnpicklingError(f"refusing dtype {spec!r} (only bool, integer, float and object dtypes)")
    return np.dtype(spec)


def _safe_scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype) or dtype.kind not in "biuf":
        raise pickle.UnpicklingError(f"refusing a scalar of dtype {dtype!r}")
    if not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise pickle.UnpicklingError("malformed numpy scalar")
    return np.frombuffer(data, dtype)[0]


def _check_shape(shape, itemsize: int) -> int:
    if (not isinstance(shape, tuple) or len(shape) > 32
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise pickle.UnpicklingError(f"malformed array shape {shape!r}")
    n = math.prod(shape)
    lim = limits.current().max_array_bytes
    if n * itemsize > lim:
        raise pickle.UnpicklingError(f"array shape {list(shape)}: {_limit_text(n * itemsize)}")
    return n


class RestrictedUnpickler(pickle._Unpickler):  # the Python implementation: its BUILD opcode can be checked
    """Unpickler that builds only numpy arrays, simple dtypes, numeric scalars and lists.

    Any other global (``os.system``, ...) is refused before it is called; ``_reconstruct`` and array
    ``__setstate__`` shapes are bounded by ``limits.max_array_bytes``; a dtype ``__setstate__`` is accepted
    only when it equals the state the dtype already has (so crafted dtype states are refused).
    """

    _GLOBALS = {
        ("numpy.core.multiarray", "_reconstruct"): _safe_reconstruct,
        ("numpy._core.multiarray", "_reconstruct"): _safe_reconstruct,
        ("numpy.core.multiarray", "scalar"): _safe_scalar,
        ("numpy._core.multiarray", "scalar"): _safe_scalar,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): _safe_dtype,
        ("builtins", "list"): list,
    }

    def find_class(self, module, name):
        try:
            return self._GLOBALS[(module, name)]
        except (KeyError, TypeError):
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}") from None

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if isinstance(inst, np.dtype):
            _check_dtype_state(inst, state)  # the dtype is already what its state says: nothing to set
        elif type(inst) is np.ndarray:
            if isinstance(state, tuple) and state and isinstance(state[-1], str):
                # a Python 2 pickle's raw data is a str, which encoding="latin1" turns into one char a byte
                state = (*state[:-1], state[-1].encode("latin1"))
            _check_array_state(state)
            inst.__setstate__(state)
        else:
            raise pickle.UnpicklingError(f"refusing to set the state of a {type(inst).__name__}")

    def load_refused(self):
        raise pickle.UnpicklingError("refusing protocol-5 bytearray/buffer opcodes (numpy never writes them)")

    dispatch = dict(pickle._Unpickler.dispatch)
    dispatch[pickle.BUILD[0]] = load_build
    for _op in (pickle.BYTEARRAY8, pickle.NEXT_BUFFER, pickle.READONLY_BUFFER):  # BYTEARRAY8 allocates its
        dispatch[_op[0]] = load_refused  # declared length (up to 2**64) before reading a byte
    del _op


def _check_dtype_state(dtype: np.dtype, state) -> None:
    native = dtype.__reduce__()[2]
    if not isinstance(state, tuple) or len(state) != len(native) or state[2:] != native[2:]:
        raise pickle.UnpicklingError(f"refusing a crafted state for dtype {dtype}")
    if state[1] not in (native[1], "|", "=", "<" if np.little_endian else ">"):
        raise pickle.UnpicklingError(f"refusing byte order {state[1]!r} for dtype {dtype}")


def _check_array_state(state) -> None:
    if not isinstance(state, tuple) or len(state) not in (4, 5):
        raise pickle.UnpicklingError("malformed array state")
    shape, dtype, _fortran, data = state[-4:]
    if not isinstance(dtype, np.dtype) or dtype.fields is not None or dtype.subdtype is not None:
        raise pickle.UnpicklingError(f"refusing array dtype {dtype!r}")
    n = _check_shape(shape, 8 if dtype.hasobject else dtype.itemsize)
    if dtype.hasobject:
        if not isinstance(data, list) or len(data) != n:
            raise pickle.UnpicklingError(f"object array of shape {list(shape)} with malformed data")
    elif not isinstance(data, bytes) or len(data) != n * dtype.itemsize:
        raise pickle.UnpicklingError(f"array of shape {list(shape)} with {type(data).__name__} data of "
                                     "the wrong size")


_UNPICKLE_ERRORS = (pickle.UnpicklingError, EOFError, AttributeError, TypeError, ValueError, IndexError,
                    KeyError, struct.error, OverflowError, RecursionError, SystemError)


def unpickle_array(payload: bytes, what: str, path) -> np.ndarray:
    """Unpickle a numpy array from ``payload`` with :class:`RestrictedUnpickler`; HbvprError if refused."""
    try:
        arr = RestrictedUnpickler(io.BytesIO(payload), encoding="latin1").load()
    except _UNPICKLE_ERRORS as exc:
        raise _fail(what, path, "refused: it may contain only numpy arrays, lists and numbers "
                                f"({_one_line(exc)})") from None
    if not isinstance(arr, np.ndarray):
        raise _fail(what, path, f"holds a {type(arr).__name__}, not an array")
    return arr

