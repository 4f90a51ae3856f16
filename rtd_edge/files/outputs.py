"""Writing outputs so that a failure never leaves half a file or clobbers an input.

Every output goes to a temporary file beside its target (``.NAME.PID.XXXXXXXX.tmp.SUFFIX``) and is
renamed onto the target only when its writer succeeded. Inside an ``OutputSet`` the renames wait
for the end of the block, so a command that fails leaves all of its outputs as they were. Only
regular files and new paths are written: a device, FIFO or socket at an output path is refused,
never replaced. ``check_outputs`` refuses, before any work, an output that is or lies in
something the command reads. ``save_image`` writes a PNG this way: the runtime's outputs, the
simulator's dataset and eval's samples share it without importing the runtime.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import functools
import os
import re
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from rtd_edge.errors import InputError, RuntimeFailure, WriteFailure

SPECIAL_FILES = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                 (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))


def _special_kind(path: str | os.PathLike) -> str | None:
    """What ``path`` (or the file a link there points to) is, when it is not a regular file or folder."""
    try:
        mode = os.stat(path).st_mode
    except OSError:   # nothing there (or a dangling link): a new file
        return None
    return next((kind for is_kind, kind in SPECIAL_FILES if is_kind(mode)), None)


def check_output_path(path: str | os.PathLike) -> Path:
    """Fail early, with one line, when ``path`` cannot be written (missing or read-only folder, special file)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    kind = _special_kind(path)
    if kind:
        raise InputError(f"{path}: is {kind}; outputs are written only to regular files or new paths")
    if not parent.is_dir():
        raise InputError(f"{path}: output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(f"{path}: output folder {parent} is not writable")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a file path")
    return path


# What _new_temp adds to a name: ".NAME.PID.XXXXXXXX.tmp" + the suffix (mkstemp's 8 random characters,
# a process id of at most 7 digits).
TEMP_NAME_OVERHEAD = len("..1234567.abcdefgh.tmp")
NAME_MAX = 255   # bytes of one path component on Linux, macOS and Windows file systems alike


def check_name_length(path: Path) -> None:
    """Refuse before any work a name whose temporary file the file system could not create."""
    name_bytes = len(os.fsencode(path.name))
    longest = NAME_MAX - TEMP_NAME_OVERHEAD - len(os.fsencode(path.suffix))
    if name_bytes > longest:
        raise InputError(f"{path.name[:40]}...: file name too long ({name_bytes} bytes; at most {longest}, "
                         "as it is first written under a longer temporary name)")


def check_output_folder(folder: str | os.PathLike) -> Path:
    """Fail early when ``folder`` is no folder, or neither it nor the folder it would be made in is writable."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder}: exists and is not a folder")
    existing = next(p for p in (folder, *folder.absolute().parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK):
        raise InputError(f"{folder}: cannot be written ({existing} is not a writable folder)")
    return folder


def make_output_folder(folder: str | os.PathLike) -> Path:
    """``folder``, made with its parents where missing; one line where it cannot be."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{folder}: cannot create the output folder ({err.strerror or err})") from None
    return folder


@contextlib.contextmanager
def one_writer(folder: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold ``folder`` (it exists) for this process alone while the block writes into it: a second
    rtd-edge process writing the same ``what`` (a run folder, a dataset folder) is refused at once.

    The lock is flock(2) on the folder itself: nothing is written into the folder, and the kernel
    releases it when its holder exits however it dies, so a killed writer leaves nothing stuck.
    """
    try:
        import fcntl
    except ImportError:   # Windows: no flock; one writer is the user's to keep
        yield
        return
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError as err:
        raise InputError(f"{folder}: cannot open the {what} ({err.strerror or err})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(f"{folder}: another rtd-edge process is writing this {what}; "
                             "wait for it to end, or stop it first") from None
        yield
    finally:
        os.close(fd)


def check_outputs(files: Iterable[str | os.PathLike] = (), folders: Iterable[str | os.PathLike] = (),
                  inputs: Iterable[str | os.PathLike | None] = (),
                  input_dirs: Iterable[str | os.PathLike | None] = ()) -> None:
    """Before any work: every output file and folder can be written, and none is or lies in an input.

    ``files`` inside one of ``folders`` that does not exist yet are only checked against the inputs.
    Inputs are told by identity (so links and hard links to them count), input folders by their
    real path (so links and ``..`` cannot lead an output into them).
    """
    files, folders = [Path(f) for f in files], [Path(f) for f in folders]
    real_parent = functools.lru_cache(maxsize=None)(os.path.realpath)
    for folder in folders:
        check_output_folder(folder)
    made_later = {os.path.realpath(f) for f in folders if not f.exists()}
    for path in files:
        check_name_length(path)
        if real_parent(path.parent) not in made_later:
            check_output_path(path)
    for folder in {p.parent for p in files} | set(folders):
        if folder.is_dir():
            _probe_writable(folder)
    read = {ident: Path(p) for p in inputs if p is not None and (ident := _identity(p))}
    read_dirs = [(Path(d), os.path.realpath(d)) for d in input_dirs if d is not None]
    for path in [*folders, *files]:
        source = read.get(_identity(path))
        if source is not None:
            raise InputError(f"{path}: is an input ({source}); refusing to overwrite it")
        _refuse_input_dirs(path, read_dirs, real_parent)


def _identity(path: str | os.PathLike) -> tuple[int, int] | None:
    """(device, inode) of the file at ``path`` or a link's target; None where there is none."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _refuse_input_dirs(path: Path, read_dirs: list[tuple[Path, str]], real_parent) -> None:
    """Both the entry a rename would replace and the file a link there points to must lie outside."""
    placed = os.path.join(real_parent(path.parent), path.name)
    targets = {placed, os.path.realpath(path)} if os.path.islink(path) else {placed}
    for folder, real in read_dirs:
        for target in targets:
            if target == real:
                raise InputError(f"{path}: is an input folder ({folder}); refusing to write into it")
            if os.path.commonpath([real, target]) == real:
                raise InputError(f"{path}: is inside an input folder ({folder}); refusing to write there")


def _probe_writable(folder: Path) -> None:
    """Create and remove a file in ``folder``: os.access says yes to root on /proc and the like."""
    try:
        fd, probe = tempfile.mkstemp(prefix=f".probe.{os.getpid()}.", suffix=".tmp", dir=folder)
    except OSError as err:
        raise InputError(f"{folder}: output folder is not writable ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(probe)


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# --- temporary files ------------------------------------------------------------------------------

def temp_file_pattern(path: Path) -> re.Pattern:
    """Our temporary files for ``path``, the creating process's id in group 1."""
    return re.compile(rf"\.{re.escape(path.name)}\.(\d+)\.[a-z0-9_]+\.tmp{re.escape(path.suffix)}")


# Any of our temporary files, to list a folder's leftovers once; which target each is for, only
# temp_file_pattern tells.
ANY_TEMP_FILE = re.compile(r"\..+\.(\d+)\.[a-z0-9_]+\.tmp(\.[^.]*)?")

# Folder -> names of temporary files there whose process no longer runs, listed at this process's
# first write into the folder (listing it at every write would cost a dataset build dearly).
_leftovers: dict[str, list[str]] = {}


def _process_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):   # another user's process, or no pid: not ours to judge
        return True
    return True


def _list_leftovers(folder: str) -> list[str]:
    try:
        with os.scandir(folder) as entries:
            return [entry.name for entry in entries
                    if (match := ANY_TEMP_FILE.fullmatch(entry.name)) and entry.is_file(follow_symlinks=False)
                    and not _process_running(int(match.group(1)))]
    except OSError:
        return []


def remove_stale_temps(path: Path) -> None:
    """Remove temporary files for ``path`` left by a process that no longer runs (killed mid-write)."""
    folder = os.path.abspath(path.parent)
    if folder not in _leftovers:
        _leftovers[folder] = _list_leftovers(folder)
    pattern = temp_file_pattern(path)
    for name in [name for name in _leftovers[folder] if pattern.fullmatch(name)]:
        with contextlib.suppress(OSError):
            os.unlink(os.path.join(folder, name))
        _leftovers[folder].remove(name)


def _new_temp(path: Path) -> Path:
    remove_stale_temps(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp" + path.suffix,
                                   dir=path.parent)
    except OSError as err:
        raise write_error(path, err) from None
    os.close(fd)
    return Path(tmp)


def _rename_into_place(tmp: Path, path: Path) -> None:
    os.chmod(tmp, 0o666 & ~current_umask())   # mkstemp makes 0600; give the usual mode
    os.replace(tmp, path)


# --- committing ----------------------------------------------------------------------------------

_open_set: contextvars.ContextVar["OutputSet | None"] = contextvars.ContextVar("rtd_edge_output_set", default=None)


class OutputSet:
    """Outputs committed together: inside the block each finished output waits in its temporary file;
    all are renamed into place when the block ends without an error, none otherwise.

    A set opened inside another joins it, so the outer block decides.
    """

    def __init__(self) -> None:
        self._staged: dict[str, tuple[Path, Path]] = {}   # real target -> (target, temporary file)
        self._outer: OutputSet | None = None
        self._token = None

    def __enter__(self) -> "OutputSet":
        self._outer = _open_set.get()
        self._token = _open_set.set(self._outer or self)
        return self._outer or self

    def __exit__(self, exc_type, exc, tb) -> None:
        _open_set.reset(self._token)
        if self._outer is not None:
            return
        try:
            if exc_type is None:
                self._commit()
        finally:
            for _, tmp in self._staged.values():
                tmp.unlink(missing_ok=True)

    def staged(self, path: str | os.PathLike) -> Path:
        """The temporary file holding ``path``'s new content until the set is committed (to read it back)."""
        return self._staged[os.path.realpath(path)][1]

    def _stage(self, path: Path, tmp: Path) -> None:
        key = os.path.realpath(path)
        if key in self._staged:   # written twice: the later content wins
            self._staged[key][1].unlink(missing_ok=True)
        self._staged[key] = (path, tmp)

    def _commit(self) -> None:
        # Of a set of several files, the old ones go first, then the new ones come: a kill between
        # two renames leaves part of one run's outputs, never one run's files beside another's.
        if len(self._staged) > 1:
            for path, _ in self._staged.values():
                try:
                    if os.path.lexists(path):
                        os.unlink(path)
                except OSError as err:
                    raise RuntimeFailure(f"{path}: cannot replace ({err.strerror or err})") from None
        for key, (path, tmp) in list(self._staged.items()):
            try:
                _rename_into_place(tmp, path)
            except OSError as err:
                raise write_error(path, err) from None
            del self._staged[key]


# Write errors that retrying the next output will not cure.
LASTING_WRITE_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS})


def write_error(path: Path, err: OSError) -> InputError | RuntimeFailure:
    """The one line for an output ``path`` that could not be written."""
    kind = WriteFailure if err.errno in LASTING_WRITE_ERRORS else RuntimeFailure
    return kind(f"{path}: cannot write ({err.strerror or err})")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds
    (inside an ``OutputSet``: when the set is committed).

    The temporary file lives in the same folder so the final ``os.replace`` is atomic.
    """
    path = check_output_path(path)
    tmp: Path | None = _new_temp(path)
    try:
        try:
            yield tmp
        except OSError as err:
            if err.errno in LASTING_WRITE_ERRORS:   # only writing fails so: it was the output's
                raise write_error(path, err) from None
            raise
        output_set = _open_set.get()
        if output_set is None:
            _rename_into_place(tmp, path)
        else:
            output_set._stage(path, tmp)
            tmp = None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def save_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Any BGR or grey uint8 image as PNG, written atomically."""
    write_output(path, encode_png(image, path))


def encode_png(image: np.ndarray, path: str | os.PathLike) -> bytes:
    """``image``'s PNG bytes; ``path`` only names the output in the error."""
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeFailure(f"{path}: could not encode PNG")
    return encoded.tobytes()


def write_output(path: str | os.PathLike, data: bytes) -> None:
    """``write_bytes_atomic``, with a write that fails said in one line (``write_error``)."""
    try:
        write_bytes_atomic(path, data)
    except OSError as err:  # folder removed meanwhile, and the like: the old file, if any, is intact
        raise write_error(Path(path), err) from None
