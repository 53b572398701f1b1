"""Writing files safely: never over the input, never half-written, never over a special file,
external data past 2 GB; reading inputs only from regular files.

Every file rectonnx writes goes to a temporary name in the destination folder first and is
renamed into place (`os.replace`, atomic on POSIX and Windows), so a crash, a full disk or
Ctrl-C leaves either the old file or the new one, never a mix, and no temporary behind.

What is at the output path decides what happens (every writer: `check_output_path`,
`write_atomic`, `write_text`, `write_bytes`, `save_model`):

- nothing, or a regular file: the new file is renamed into place;
- a symlink to a regular file: the write goes through the link: the temporary is made
  beside the link's final target and renamed onto it, so the link stays a link and its
  target holds the new content (the link itself is never replaced);
- a symlink to nothing (dangling, or into a missing folder), or a symlink loop: refused;
- a folder, a FIFO, a character or block device (`/dev/null`; `/dev/stdout` on a terminal
  or a pipe), a socket, or a symlink to one of these: refused, naming what it is; it is
  left as it was;
- with external data (`save_model`), the model and `<target>.data` are written beside the
  model's real path; a symlink into another folder is refused (the model finds its data
  beside the path it is opened by), and so is a `.data` path that is a symlink or not a
  regular file.

The output is compared with the inputs through symlinks, so "output path is the input" is
refused however the path is spelled. Inputs (`paths.check_input_file`) are checked with `stat`
only, never opened first (opening a FIFO for reading blocks): a missing path is "not found",
one that exists but is not a regular file (a FIFO, `/dev/stdin`, a folder) says so.
"""

from __future__ import annotations

import errno
import os
import shutil
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

import onnx

from .errors import RectonnxError
from .paths import kind as _kind

PROTOBUF_LIMIT = 2**31 - 1


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _output_target(out: Path) -> Path:
    """The real path a write to `out` replaces: `out` resolved through any symlinks. A
    RectonnxError if there is nothing a file can be written to (see the module docstring);
    only stats, never opens."""
    try:
        st = os.stat(out)
    except (FileNotFoundError, NotADirectoryError):
        if os.path.islink(out):
            raise RectonnxError(f"{out}: is a symlink to {os.readlink(out)}, which does not "
                                "exist; give a file path (rectonnx writes through a symlink "
                                "only to an existing file)") from None
        if not out.parent.is_dir():
            raise RectonnxError(f"{out.parent}: output folder does not exist") from None
        return Path(os.path.realpath(out))
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise RectonnxError(f"{out}: is a symlink loop; give a file path") from None
        raise
    if stat.S_ISREG(st.st_mode):
        return Path(os.path.realpath(out))
    if stat.S_ISDIR(st.st_mode) and not os.path.islink(out):
        raise RectonnxError(f"{out}: is a folder; give a file name for the output")
    raise RectonnxError(f"{out}: is {_kind(out, st.st_mode)}, not a regular file; give a "
                        "file path")


def check_output_path(out: str | Path, *inputs: str | Path | None) -> Path:
    """`out` as a Path, or a RectonnxError if writing there would lose an input or cannot
    work (folder missing, a folder, FIFO, device or socket in the way, a dangling symlink).
    """
    out = Path(out)
    _output_target(out)
    for src in inputs:
        if src is None:
            continue
        src = Path(src)
        if _same_file(out, src) or os.path.realpath(out) == os.path.realpath(src):
            raise RectonnxError(f"{out}: output path is the input {src}; choose another path")
    return out


def _mode_for_new_file() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask  # mkstemp's 0600 is not what a user expects of an output


def _unchanged(out: Path, target: Path) -> None:
    """Just before the rename: `out` still leads to `target` and nothing special is there
    (the write may have taken minutes)."""
    now = _output_target(out)
    if now != target:
        raise RectonnxError(f"{out}: changed while the output was being written (it now "
                            f"leads to {now}); nothing written")


def write_atomic(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call `write(tmp)` to produce a temporary file beside the output's real path (through
    symlinks), then rename it into place there.

    On any failure (including KeyboardInterrupt) the temporary is removed and `path` is left
    as it was. Refuses outputs that are not regular files (module docstring).
    """
    out = Path(path)
    target = _output_target(out)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.chmod(tmp_path, _mode_for_new_file())
        _unchanged(out, target)
        os.replace(tmp_path, target)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return out


def write_text(path: str | Path, text: str, *, source: str | Path | None = None) -> Path:
    """Write `text` to `path` atomically, refusing to overwrite `source`."""
    out = check_output_path(path, source)
    return write_atomic(out, lambda p: p.write_text(text, encoding="utf-8"))


def write_bytes(path: str | Path, data: bytes, *, source: str | Path | None = None) -> Path:
    """Write `data` to `path` atomically, refusing to overwrite `source`."""
    out = check_output_path(path, source)
    return write_atomic(out, lambda p: p.write_bytes(data))


def _external_paths(out: Path) -> tuple[Path, Path]:
    """(model, data): the real paths `save_model` with external data replaces, or a
    RectonnxError. The data is `<model>.data` beside the model's real path; a symlink is
    followed only within its own folder, since the model's data location is read relative
    to the path it is opened by, and the data path must be a regular file or nothing."""
    target = _output_target(out)
    if target.parent != Path(os.path.realpath(out.parent)):
        raise RectonnxError(f"{out}: is a symlink into another folder ({target}); a model "
                            "with external data finds its data beside the path it is opened "
                            "by, so give the real path")
    data = target.parent / f"{target.name}.data"
    try:
        st = os.lstat(data)
    except FileNotFoundError:
        return target, data
    if not stat.S_ISREG(st.st_mode):
        what = f"a symlink ({os.readlink(data)})" if stat.S_ISLNK(st.st_mode) else \
            _kind(data, st.st_mode)
        raise RectonnxError(f"{data}: the model's external data file is {what}, not a "
                            "regular file; remove it or give another output path")
    return target, data


def save_model(model: onnx.ModelProto, path: str | Path, *, source: str | Path | None = None,
               external_data: bool | None = None) -> Path:
    """Write `model` to `path` atomically (temporary file in the same folder, then rename).

    Refuses to overwrite `source` (the input model), and outputs that are not regular files;
    a symlink is written through (module docstring). Weights go to `<name>.data` beside the
    model (`<name>` of the real path) when `external_data` is True, or, by default, when the
    model would pass protobuf's 2 GB limit. With external data, both files are written in a
    private temporary folder beside the model and renamed into place, data first (onnx
    appends to an existing data file, so writing in place would grow a stale one).
    """
    out = check_output_path(path, source)
    if external_data is None:
        external_data = model.ByteSize() > PROTOBUF_LIMIT - (64 << 20)
    if not external_data:
        return write_atomic(out, lambda p: onnx.save_model(model, str(p)))
    target, data = _external_paths(out)
    copy = onnx.ModelProto()
    copy.CopyFrom(model)  # onnx moves the tensors of the model it saves out to the data file
    model = copy
    folder = target.parent
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder))
    try:
        onnx.save_model(model, str(tmp_dir / target.name), save_as_external_data=True,
                        all_tensors_to_one_file=True, location=data.name, size_threshold=1024)
        if _external_paths(out) != (target, data):
            raise RectonnxError(f"{out}: changed while the output was being written; nothing "
                                "written")
        mode = _mode_for_new_file()
        for name in (data.name, target.name):  # data first: the model must never lack its data
            if (tmp_dir / name).exists():
                os.chmod(tmp_dir / name, mode)
                os.replace(tmp_dir / name, folder / name)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return out
