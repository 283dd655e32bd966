"""Kill a command at its N-th file-system write: the fault-injection harness of the tests.

    python tests/fault_harness.py N MODE[:KIND] MODULE [ARGS...]

runs ``MODULE.main(ARGS)`` (what ``python -m MODULE ARGS`` runs) with the write points below wrapped; the N-th call (counted over
all of them, from 1) SIGKILLs the process: before the call (``MODE=before``) or, for a call that
writes a file's bytes, after writing half of them (``MODE=partial``: a torn write). ``N=0`` never
kills; ``:KIND`` counts only that kind of write point (e.g. ``partial:torch.save``: the N-th
checkpoint write is torn). :func:`counting` counts the same calls in-process, so a test picks kill points from an
uninterrupted reference run. Write points: renames (``os.replace``, ``os.rename``: the commits
of atomic writes), ``torch.save``, ``numpy.save``, PIL's ``Image.save``, ``Path.write_text``
and ``open`` for writing/appending in the training loop's module (its metrics log).
"""
from __future__ import annotations

import contextlib
import io
import os
import signal
import sys
import threading

_lock = threading.Lock()


class _Switch:
    def __init__(self, kill_at: int = 0, mode: str = "before", only: str = ""):
        self.kill_at, self.mode, self.only, self.count = kill_at, mode, only, 0
        self.kinds = {}

    def hit(self, what: str) -> bool:
        """Count this call; True when it is the one to kill at."""
        with _lock:
            self.kinds[what] = self.kinds.get(what, 0) + 1
            if self.only and what != self.only:
                return False
            self.count += 1
            return self.count == self.kill_at


def _die():
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _install(sw: _Switch):
    """Wrap every write point; returns a function that restores them."""
    import pathlib

    import numpy as np
    import torch
    from PIL import Image

    undo = []

    def patch(obj, name, make):
        orig = getattr(obj, name)
        setattr(obj, name, make(orig))
        undo.append((obj, name, orig))

    def simple(what):
        def make(orig):
            def f(*a, **k):
                if sw.hit(what):
                    _die()
                return orig(*a, **k)
            return f
        return make

    def bytes_writer(what, to_bytes):
        # partial mode: half of the bytes reach the file, then the process dies
        def make(orig):
            def f(obj, target, *a, **k):
                if sw.hit(what):
                    if sw.mode == "partial":
                        data = to_bytes(orig, obj, *a, **k)
                        if hasattr(target, "write"):
                            target.write(data[: len(data) // 2])
                            target.flush()
                        else:
                            with open(target, "wb") as fh:
                                fh.write(data[: len(data) // 2])
                    _die()
                return orig(obj, target, *a, **k)
            return f
        return make

    def torch_bytes(orig, obj, *a, **k):
        b = io.BytesIO()
        orig(obj, b, *a, **k)
        return b.getvalue()

    def image_save(orig):
        def f(self, fp, *a, **k):
            if sw.hit("Image.save"):
                if sw.mode == "partial":
                    b = io.BytesIO()
                    orig(self, b, *a, **k)
                    with open(fp, "wb") as fh:
                        fh.write(b.getvalue()[: len(b.getvalue()) // 2])
                _die()
            return orig(self, fp, *a, **k)
        return f

    def np_save(orig):
        def f(file, arr, *a, **k):
            if sw.hit("np.save"):
                if sw.mode == "partial":
                    b = io.BytesIO()
                    orig(b, arr, *a, **k)
                    with open(file, "wb") as fh:
                        fh.write(b.getvalue()[: len(b.getvalue()) // 2])
                _die()
            return orig(file, arr, *a, **k)
        return f

    def write_text(orig):
        def f(self, data, *a, **k):
            if sw.hit("write_text"):
                if sw.mode == "partial":
                    with open(self, "w") as fh:
                        fh.write(data[: len(data) // 2])
                _die()
            return orig(self, data, *a, **k)
        return f

    patch(os, "replace", simple("rename"))
    patch(os, "rename", simple("rename"))
    patch(torch, "save", bytes_writer("torch.save", torch_bytes))
    patch(np, "save", np_save)
    patch(Image.Image, "save", image_save)
    patch(pathlib.Path, "write_text", write_text)
    try:
        import train.train as tt
    except ImportError:
        tt = None
    if tt is not None:
        def opener(path, mode="r", *a, **k):
            if any(c in mode for c in "wa") and sw.hit("open"):
                _die()
            return open(path, mode, *a, **k)
        tt.open = opener
        undo.append((tt, "open", None))

    def restore():
        for obj, name, orig in reversed(undo):
            if orig is None:
                delattr(obj, name)
            else:
                setattr(obj, name, orig)
    return restore


@contextlib.contextmanager
def counting(only: str = ""):
    """Count the write points hit inside the block (``only``: just that kind): yields the switch."""
    sw = _Switch(0, only=only)
    restore = _install(sw)
    try:
        yield sw
    finally:
        restore()


if __name__ == "__main__":
    n, mode, module, *args = sys.argv[1:]
    only = ""
    if ":" in mode:
        mode, only = mode.split(":", 1)
    import importlib
    mod = importlib.import_module(module)     # imported first, so its module globals are the patched ones
    _install(_Switch(int(n), mode, only))
    sys.argv = [module] + args
    sys.exit(mod.main(args))
