"""Reading motion pickles (PHC / SMPLSim joblib dumps, MoSh++ output) without running their code.

A pickle is a program: loading one with :mod:`pickle` may call any function it names. This
module's unpickler builds only plain data -- ``dict``, ``list``, ``tuple``, ``set``, ``str``,
``bytes``, numbers, ``collections.OrderedDict`` and numpy arrays, scalars and dtypes -- and
refuses any other global the file asks for, with one line naming the file and the global,
before anything is called. Arrays are made by our own wrappers of numpy's reconstructors, so
``numpy.ndarray`` itself is never callable from the file.

Files read (facts from joblib's ``numpy_pickle.py`` and ``compressor.py``, not its code):

- plain pickles, protocols 0-5, Python 2 ones included (strings decoded as latin-1, as PHC
  and ProtoMotions load them);
- joblib dumps: a pickle in which each numpy array is a ``joblib.numpy_pickle.
  NumpyArrayWrapper`` (state: shape, order, dtype, ``numpy_array_alignment_bytes``) followed
  in the stream, right after its BUILD opcode, by one padding-length byte and that many
  padding bytes (joblib >= 1.2) and then the array's raw bytes;
- whole-file compression as joblib writes it: zlib (``compress=True``), gzip, bz2, xz/lzma.

Sizes are bounded by the input: the file (and its decompressed stream) must be at most
:data:`MAX_PICKLE_BYTES`, and an array may not claim more bytes than the stream still holds.
"""

from __future__ import annotations

import bz2
import codecs
import io
import lzma
import math
import pickle
import zlib
from collections import OrderedDict
from pathlib import Path

import numpy as np

from polymimic.errors import UserError

MAX_PICKLE_BYTES = 1 << 30  # 1 GiB, before and after decompression

_RECONSTRUCT = np.ndarray.__reduce__(np.zeros(1))[0]  # numpy's _reconstruct
_SCALAR = np.float64(0.0).__reduce__()[0]  # numpy's multiarray.scalar
_FROMBUFFER = np.zeros(1).__reduce_ex__(5)[0]  # numpy's _frombuffer (protocol 5)


class RefusedGlobal(pickle.UnpicklingError):
    """The pickle asked for a global outside the allowed set."""

    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")
        self.module, self.name = module, name


class _NdarrayType:
    """Stands for ``numpy.ndarray`` inside a pickle: an argument our reconstructor accepts,
    never a callable."""


_NDARRAY = _NdarrayType()


def _reconstruct(cls, shape, dtype):
    if cls is not _NDARRAY:
        raise pickle.UnpicklingError(f"_reconstruct of {type(cls).__name__}, not ndarray")
    if int(np.prod(shape, dtype=np.int64)) > 1:  # numpy pickles an empty placeholder
        raise pickle.UnpicklingError(f"_reconstruct with shape {shape}")
    return _RECONSTRUCT(np.ndarray, shape, dtype)


def _dtype(obj, align=False, copy=False):
    return np.dtype(obj, align, copy)


def _encode(text, encoding="latin1"):
    if not isinstance(text, str) or encoding.replace("-", "") != "latin1":
        raise pickle.UnpicklingError("_codecs.encode outside the protocol-2 bytes form")
    return codecs.encode(text, "latin1")


class _JoblibArray:
    """Stands for ``joblib.numpy_pickle.NumpyArrayWrapper``: the BUILD opcode that sets its
    state is followed by the array's bytes, which :class:`_SafeUnpickler` reads in its place."""

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise pickle.UnpicklingError("joblib array wrapper state is not a dict")
        self.state = state


def _reconstructor(cls, base, state):
    """copyreg._reconstructor as protocols 0-1 use it for joblib's wrapper, and for nothing else."""
    if cls is not _JoblibArray or base is not object or state is not None:
        raise pickle.UnpicklingError("copyreg._reconstructor of anything but joblib's wrapper")
    return _JoblibArray()


_ALLOWED = {
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("collections", "OrderedDict"): OrderedDict,
    ("_codecs", "encode"): _encode,
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    ("joblib.numpy_pickle", "NumpyArrayWrapper"): _JoblibArray,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("builtins", "object"): object,  # only as _reconstructor's base
}
for _core in ("numpy.core", "numpy._core"):  # numpy 1.x and 2.x spell their modules so
    _ALLOWED[(f"{_core}.multiarray", "_reconstruct")] = _reconstruct
    _ALLOWED[(f"{_core}.multiarray", "scalar")] = _SCALAR
    _ALLOWED[(f"{_core}.numeric", "_frombuffer")] = _FROMBUFFER
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}


class _SafeUnpickler(pickle._Unpickler):  # the pure-Python one: its opcodes can be extended
    dispatch = pickle._Unpickler.dispatch.copy()

    def __init__(self, stream: io.BytesIO):
        super().__init__(stream, encoding="latin1")
        self.stream = stream
        self.stream_size = len(stream.getbuffer())

    def find_class(self, module, name):
        module = _PY2_MODULES.get(module, module)
        found = _ALLOWED.get((module, name))
        if found is None:
            raise RefusedGlobal(module, name)
        return found

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("persistent ids are not supported")

    def load_build(self):
        if len(self.stack) >= 2 and isinstance(self.stack[-2], np.ndarray):
            _check_array_state(self.stack[-1])
        super().load_build()
        if isinstance(self.stack[-1], _JoblibArray):
            self.stack[-1] = self._read_joblib_array(self.stack[-1].state)

    dispatch[pickle.BUILD[0]] = load_build

    def _read_joblib_array(self, state: dict) -> np.ndarray:
        dtype, shape, order = state.get("dtype"), state.get("shape"), state.get("order", "C")
        if not isinstance(dtype, np.dtype) or not isinstance(shape, tuple) or order not in "CF":
            raise pickle.UnpicklingError("joblib array wrapper without dtype/shape/order")
        if dtype.hasobject:  # joblib writes object arrays as a nested pickle
            array = _SafeUnpickler(self.stream).load()
            if not isinstance(array, np.ndarray):
                raise pickle.UnpicklingError("joblib object array is not an array")
            return array
        if state.get("numpy_array_alignment_bytes") is not None:
            padding = self.stream.read(1)
            self.stream.read(int.from_bytes(padding, "little"))
        count = int(np.prod([int(n) for n in shape], dtype=np.int64))
        nbytes = count * dtype.itemsize
        if count < 0 or nbytes > self.stream_size - self.stream.tell():
            raise pickle.UnpicklingError(
                f"joblib array of shape {shape} needs {nbytes} bytes; the file holds fewer"
            )
        array = np.frombuffer(self.stream.read(nbytes), dtype=dtype, count=count).copy()
        if order == "F":
            return array.reshape(shape[::-1]).transpose()
        return array.reshape(shape)


def _check_array_state(state) -> None:
    """An ndarray's pickled state (version, shape, dtype, fortran, data) must hold exactly the
    data its shape claims, before numpy allocates that shape."""
    if not isinstance(state, tuple) or len(state) not in (4, 5):
        raise pickle.UnpicklingError("ndarray state is not a 4- or 5-tuple")
    shape, dtype, data = state[-4], state[-3], state[-1]
    if not isinstance(dtype, np.dtype) or not isinstance(shape, tuple):
        raise pickle.UnpicklingError("ndarray state without a dtype and a shape")
    count = math.prod(int(n) for n in shape)
    if dtype.hasobject:
        ok = isinstance(data, list) and len(data) == count
    else:
        # str: a Python 2 pickle's data, decoded as latin-1 (one character a byte)
        ok = isinstance(data, (bytes, bytearray, str)) and len(data) == count * dtype.itemsize
    if not ok:
        raise pickle.UnpicklingError(f"ndarray of shape {shape} does not hold its data")


def _decompress(path: Path, data: bytes) -> bytes:
    """The pickle stream of a file as joblib may have compressed it, at most MAX bytes."""
    if data.startswith(b"\x78"):  # zlib, joblib's compress=True
        engine = zlib.decompressobj()
    elif data.startswith(b"\x1f\x8b"):
        engine = zlib.decompressobj(wbits=31)
    elif data.startswith(b"BZh"):
        engine = bz2.BZ2Decompressor()
    elif data.startswith((b"\xfd7zXZ", b"\x5d\x00")):
        engine = lzma.LZMADecompressor()
    elif data.startswith(b"ZF"):
        raise UserError(f"{path}: a joblib < 0.10 pickle (arrays in side files): not supported")
    elif data.startswith(b"\x04\x22\x4d\x18"):
        raise UserError(f"{path}: an lz4-compressed joblib pickle: not supported")
    else:
        return data
    try:
        out = engine.decompress(data, MAX_PICKLE_BYTES + 1)
    except (zlib.error, OSError, EOFError, lzma.LZMAError, ValueError) as e:
        raise UserError(f"{path}: compressed stream is corrupt ({e})") from None
    if len(out) > MAX_PICKLE_BYTES:
        raise UserError(f"{path}: decompresses to more than {MAX_PICKLE_BYTES} bytes")
    return out


def load_pickle(path: str | Path):
    """The plain data of a pickle or joblib file; anything else is refused in one line."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_PICKLE_BYTES:
            raise UserError(f"{path}: {size} bytes, more than the {MAX_PICKLE_BYTES} allowed")
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except (IsADirectoryError, PermissionError, OSError) as e:
        raise UserError(f"{path}: cannot be read ({e.strerror or e})") from None
    stream = io.BytesIO(_decompress(path, data))
    try:
        return _SafeUnpickler(stream).load()
    except RefusedGlobal as e:
        raise UserError(
            f"{path}: refused: the pickle asks for the global '{e.module}.{e.name}'; only numpy "
            "arrays and plain containers are loaded (nothing in the file was run)"
        ) from None
    except Exception as e:  # a malformed stream can fail in any opcode handler
        detail = str(e)[:200] or type(e).__name__
        raise UserError(f"{path}: not a readable pickle ({detail})") from None
