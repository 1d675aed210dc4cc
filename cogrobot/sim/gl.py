"""What a process does once before its first MuJoCo OpenGL context (every simulator plugin that renders calls it).

- ``MUJOCO_GL`` defaults to ``egl`` (headless; a value the user set is left alone). mujoco reads it once, when
  it is first imported: if that happened before this call with the variable unset, mujoco has picked its own
  default (GLFW, which needs a display) and this can no longer change it, so it warns (set ``MUJOCO_GL=egl``
  in the environment, or build the simulator before anything imports mujoco).
- triton's LLVM is loaded first, when triton is installed (torch's CUDA wheels bring it; diffusers and
  torchvision import it): on a machine without a GPU, MuJoCo's EGL context runs on Mesa's llvmpipe, which
  loads the system's LLVM, and loading ``triton/_C/libtriton.so`` after that segfaults the process (seen
  here: a render, then ``import torchvision`` -> SIGSEGV in triton/knobs.py). Loaded the other way round both
  work, so this preloads the library (about 0.3 s, once per process) and the import order of the user's code
  no longer matters.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import sys
import warnings
from pathlib import Path

_done = False


def prepare_gl() -> None:
    """Call before creating a MuJoCo renderer or robosuite environment with cameras (cheap after the first call)."""
    global _done
    if _done:
        return
    _done = True
    if "MUJOCO_GL" not in os.environ and "mujoco" in sys.modules:
        warnings.warn(
            "mujoco was imported before cogrobot.sim.gl.prepare_gl with MUJOCO_GL unset, so it uses its default "
            "GL backend (GLFW, needs a display); set MUJOCO_GL=egl in the environment for headless rendering",
            RuntimeWarning,
            stacklevel=2,
        )
    os.environ.setdefault("MUJOCO_GL", "egl")
    spec = importlib.util.find_spec("triton")
    if spec is None or spec.origin is None:
        return
    lib = Path(spec.origin).parent / "_C" / "libtriton.so"
    if lib.is_file():
        try:
            ctypes.CDLL(str(lib))
        except OSError:  # a broken triton install: importing it would fail the same way with or without MuJoCo
            pass
