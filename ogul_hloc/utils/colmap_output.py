"""Keep pycolmap / COLMAP quiet: glog lines and C++ stdout are shown only when verbose."""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
from collections.abc import Iterator

import pycolmap

# glog severities: 0 INFO, 1 WARNING, 2 ERROR, 3 FATAL
QUIET_MIN_LOG_LEVEL = 2


@contextlib.contextmanager
def colmap_output(verbose: bool = False) -> Iterator[None]:
    """Run pycolmap calls inside: quiet unless verbose; on an error the captured text is shown.

    Quiet means COLMAP's glog lines below ERROR are dropped (``pycolmap.logging.minloglevel``)
    and what COLMAP prints to std::cout is captured (through ``pycolmap.ostream``). Our own
    logger and tqdm bars (stderr) are untouched. The previous glog level is restored on exit.
    """
    if verbose:
        with pycolmap.ostream():
            yield
        return
    previous = pycolmap.logging.minloglevel
    buffer = io.StringIO()
    pycolmap.logging.minloglevel = max(previous, QUIET_MIN_LOG_LEVEL)
    try:
        with contextlib.redirect_stdout(buffer), pycolmap.ostream(stdout=True, stderr=False):
            yield
    except BaseException:
        text = buffer.getvalue()
        if text:
            sys.stderr.write(f"--- COLMAP output before the error ---\n{text}\n")
        raise
    finally:
        pycolmap.logging.minloglevel = previous


@contextlib.contextmanager
def native_output_silenced(verbose: bool = False) -> Iterator[None]:
    """Drop what native code writes straight to the stdout / stderr file descriptors (faiss's
    k-means warnings, for one) unless verbose; on an error the dropped text is shown."""
    if verbose:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        try:
            for fd in (1, 2):
                os.dup2(tmp.fileno(), fd)
            yield
        except BaseException:
            for fd, copy in saved.items():
                os.dup2(copy, fd)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
            if text:
                sys.stderr.write(f"--- native output before the error ---\n{text}\n")
            raise
        finally:
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
