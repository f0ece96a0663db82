"""Reading npz archives of untrusted origin: no pickles, sizes checked before reading, one
error line per problem.

``np.load`` believes what an archive declares: a 1 KB member whose .npy header claims 10^12
rows makes it allocate terabytes, and a damaged zip raises whichever of BadZipFile, zlib.error,
EOFError, OSError, NotImplementedError (an unknown compression method) or RuntimeError (an
"encrypted" member) the damage leads to. :class:`NpzArchive` checks each member's header
against the member's stored size (and the stored size against the compressed size and a cap)
before reading it, reads it with ``allow_pickle=False``, and turns every failure into one
:class:`UserError` line naming the file and the array.
"""

from __future__ import annotations

import math
import struct
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

from polymimic.errors import UserError

MAX_ARRAY_BYTES = 2**31  # one array, uncompressed
MAX_HEADER_BYTES = 10_000  # numpy's own limit for headers it parses without trusting the file
# deflate cannot expand data more than about 1032-fold: a member claiming more is lying
MAX_DEFLATE_RATIO = 1100
_NPY_MAGIC = b"\x93NUMPY"
# what the zip and npy readers raise on damaged input (each checked on the fuzz corpus)
READ_ERRORS = (
    zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, IndexError,
    TypeError, OverflowError, NotImplementedError, RuntimeError, struct.error, SyntaxError,
    RecursionError, tokenize.TokenError,
)  # fmt: skip


def one_line(e: BaseException | str, limit: int = 200) -> str:
    """An exception's text on one line, at most ``limit`` characters."""
    text = " ".join(str(e).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class NpzArchive:
    """An npz file opened for reading: ``keys``, ``key in archive``, ``archive.array(key)``.

    ``error`` is the UserError subclass raised (``ClipError`` for clip files); ``what`` names
    the kind of file, ``unreadable`` says what a file that is no zip archive is not.
    """

    def __init__(
        self,
        path: str | Path,
        error: type[UserError] = UserError,
        what: str = "file",
        unreadable: str = "not a readable npz file",
    ):
        self.path = Path(path)
        self.error = error
        try:
            self._zip = zipfile.ZipFile(self.path)
        except FileNotFoundError:
            self.fail(f"no such {what}")
        except IsADirectoryError:
            self.fail(f"is a folder, not a {what}")
        except PermissionError:
            self.fail(f"cannot read the {what} (permission denied)")
        except READ_ERRORS as e:
            if self.path.is_file() and self._starts_with(_NPY_MAGIC):
                self.fail(f"{unreadable}: a single .npy array, not an npz archive")
            self.fail(f"{unreadable} ({one_line(e)})")
        self.keys = [n[: -len(".npy")] for n in self._zip.namelist() if n.endswith(".npy")]

    def fail(self, problem: str):
        raise self.error(f"{self.path}: {problem}") from None

    def _starts_with(self, magic: bytes) -> bool:
        with open(self.path, "rb") as f:
            return f.read(len(magic)) == magic

    def __contains__(self, key: str) -> bool:
        return key in self.keys

    def __enter__(self) -> NpzArchive:
        return self

    def __exit__(self, *exc) -> None:
        self._zip.close()

    def describe_keys(self, limit: int = 12) -> str:
        shown = sorted(self.keys)[:limit]
        more = f" and {len(self.keys) - limit} more" if len(self.keys) > limit else ""
        return f"{shown}{more}"

    def array(self, key: str, kinds: str = "biufcUS") -> np.ndarray:
        """The array ``key``; its dtype's kind must be one of ``kinds`` (numpy's kind letters:
        b bool, i/u integers, f floats, c complex, U/S strings)."""
        try:
            info = self._zip.getinfo(f"{key}.npy")
        except KeyError:
            self.fail(f"missing key '{key}'; the file has {self.describe_keys()}")
        if info.file_size > MAX_ARRAY_BYTES:
            self.fail(f"array '{key}' claims {info.file_size} bytes (more than 2 GiB)")
        if info.compress_type != zipfile.ZIP_STORED and info.file_size > (
            MAX_DEFLATE_RATIO * info.compress_size + 4096
        ):
            self.fail(
                f"array '{key}' claims {info.file_size} bytes from {info.compress_size} "
                "compressed bytes: the archive is damaged"
            )
        try:
            shape, dtype, header_bytes = self._header(info)
            if dtype.hasobject:
                self.fail(f"array '{key}' holds Python objects (pickles are never loaded)")
            if dtype.kind not in kinds:
                self.fail(f"array '{key}' has dtype {dtype}, not one of the kinds '{kinds}'")
            data_bytes = math.prod(shape) * dtype.itemsize
            if header_bytes + data_bytes != info.file_size:
                self.fail(
                    f"array '{key}' declares shape {shape} of {dtype} ({data_bytes} bytes) but "
                    f"the file holds {info.file_size - header_bytes} bytes for it"
                )
            with self._zip.open(info) as f:
                return np.load(f, allow_pickle=False)
        except UserError:
            raise
        except READ_ERRORS as e:
            self.fail(f"array '{key}' cannot be read ({one_line(e)})")

    def _header(self, info: zipfile.ZipInfo) -> tuple[tuple, np.dtype, int]:
        """(shape, dtype, bytes before the data) of a member, from its .npy header."""
        fmt = np.lib.format
        with self._zip.open(info) as f:
            prefix = f.read(len(_NPY_MAGIC) + 2)
            if prefix[: len(_NPY_MAGIC)] != _NPY_MAGIC:
                raise ValueError("not a .npy array")
            version = (prefix[-2], prefix[-1])
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f".npy format version {version} is not supported")
            size = 2 if version == (1, 0) else 4
            length = int.from_bytes(f.read(size), "little")
            if length > MAX_HEADER_BYTES:
                raise ValueError(f"its header claims {length} bytes")
        with self._zip.open(info) as f:
            fmt.read_magic(f)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _fortran, dtype = read(f, max_header_size=MAX_HEADER_BYTES)
            return shape, dtype, f.tell()
