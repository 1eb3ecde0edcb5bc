"""The optional C++ CPU kernel of the sparse conv (``csrc/sparse_conv.cpp``): build, load, dispatch.

``make setup`` builds it (``python -m sft3d.train.conv_kernel build``) with torch's C++ extension
tooling into the environment (``<sys.prefix>/sft3d-kernels``, or ``$SFT3D_KERNEL_DIR``); a process
only loads a build whose name carries the hash of the source and flags, so an edited source is never
run stale. Without a build (no compiler, another environment) every conv runs the pure-PyTorch
reference in :mod:`sft3d.train.sparse`, which gives the same values to float rounding.

``$SFT3D_SPARSE_CONV`` picks the backend: ``auto`` (default: the kernel on CPU tensors when built),
``torch`` (always the reference), ``cpp`` (the kernel, an error when it is not built).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import sys
from functools import cache
from pathlib import Path
from types import ModuleType

SOURCE = Path(__file__).resolve().parent / "csrc" / "sparse_conv.cpp"
CFLAGS = ("-O3", "-march=native", "-fopenmp")
LDFLAGS = ("-fopenmp",)
BACKENDS = ("auto", "torch", "cpp")


class KernelUnavailable(RuntimeError):
    """``SFT3D_SPARSE_CONV=cpp`` but the kernel is not built (or does not load)."""


@cache
def module_name() -> str:
    """``sft3d_conv_<hash>``: the hash of the source, the flags and the torch version it builds against."""
    import torch

    h = hashlib.sha256(SOURCE.read_bytes())
    h.update(repr((CFLAGS, LDFLAGS, torch.__version__)).encode())
    return f"sft3d_conv_{h.hexdigest()[:12]}"


def build_root() -> Path:
    return Path(os.environ.get("SFT3D_KERNEL_DIR") or Path(sys.prefix) / "sft3d-kernels")


def built_library() -> Path:
    """Where this source's build is (it may not exist)."""
    name = module_name()
    return build_root() / name / f"{name}.so"


def build(verbose: bool = False) -> Path:
    """Compile the kernel (a no-op when this source's build exists); returns the library's path."""
    from torch.utils.cpp_extension import load

    # torch runs `ninja` from PATH: the environment's own (the train extra installs it) comes first
    os.environ["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    name = module_name()
    folder = build_root() / name
    folder.mkdir(parents=True, exist_ok=True)
    load(
        name=name,
        sources=[str(SOURCE)],
        extra_cflags=list(CFLAGS),
        extra_ldflags=list(LDFLAGS),
        build_directory=str(folder),
        verbose=verbose,
    )
    _load_from.cache_clear()
    return folder / f"{name}.so"


def _loaded() -> ModuleType | None:
    return _load_from(str(built_library()))


@cache
def _load_from(library: str) -> ModuleType | None:
    import torch  # noqa: F401  (the library links against torch's, which must be loaded first)

    path = Path(library)
    if not path.is_file():
        return None
    loader = importlib.machinery.ExtensionFileLoader(path.stem, str(path))
    spec = importlib.util.spec_from_file_location(path.stem, path, loader=loader)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    try:
        loader.exec_module(mod)
    except ImportError:
        return None
    return mod


def backend() -> str:
    """``$SFT3D_SPARSE_CONV``, checked."""
    value = os.environ.get("SFT3D_SPARSE_CONV", "auto") or "auto"
    if value not in BACKENDS:
        raise ValueError(f"SFT3D_SPARSE_CONV={value!r}: use one of {', '.join(BACKENDS)}")
    return value


def kernel() -> ModuleType | None:
    """The loaded kernel module when the backend asks for it (None: run the reference)."""
    choice = backend()
    if choice == "torch":
        return None
    mod = _loaded()
    if mod is None and choice == "cpp":
        raise KernelUnavailable(
            f"SFT3D_SPARSE_CONV=cpp but the sparse-conv kernel is not built at {built_library()}: "
            "run `python -m sft3d.train.conv_kernel build` (make setup does)"
        )
    return mod


def active(device: str) -> str:
    """``"cpp"`` or ``"torch"``: what the convs of a model on ``device`` run (CUDA: always torch)."""
    return "cpp" if str(device).startswith("cpu") and kernel() is not None else "torch"


def describe() -> str:
    """One line: which backend CPU convs use here."""
    choice = backend()
    if choice == "torch":
        return "sparse conv: pure PyTorch (SFT3D_SPARSE_CONV=torch)"
    if _loaded() is not None:
        return f"sparse conv: C++ kernel {built_library()}"
    return f"sparse conv: pure PyTorch (no kernel built at {built_library()}; make setup builds it)"


def main(argv: list[str]) -> int:
    if argv[:1] == ["build"]:
        try:
            path = build(verbose="-v" in argv)
        except Exception as e:  # a missing compiler is not fatal: the reference conv runs instead
            print(
                f"sft3d: the sparse-conv kernel did not build ({type(e).__name__}: {str(e).splitlines()[0]}); "
                "training and inference use the pure-PyTorch conv",
                file=sys.stderr,
            )
            return 0 if "--optional" in argv else 1
        print(f"sparse-conv kernel: {path}")
        return 0
    if argv[:1] == ["status"]:
        print(describe())
        return 0
    print("usage: python -m sft3d.train.conv_kernel build [-v] [--optional] | status", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
