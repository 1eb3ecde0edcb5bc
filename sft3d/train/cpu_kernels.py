"""The optional C++ CPU kernels (``csrc/cpu_kernels.cpp``): build, load, dispatch.

What they compute, each also written in PyTorch as the reference and the fallback: the sparse conv
and its gradients and the submanifold kernel map (:mod:`sft3d.train.sparse`), the mask centres and
pooled attention masks of the decoder (:mod:`sft3d.train.decoder`), and one decoder layer's loss sums
(:mod:`sft3d.train.losses`) — each one pass over the data instead of a chain of (M, Q) tensors.

``make setup`` builds it (``python -m sft3d.train.cpu_kernels build``) with torch's C++ extension
tooling into the environment (``<sys.prefix>/sft3d-kernels``, or ``$SFT3D_KERNEL_DIR``); a process
only loads a build whose name carries the hash of the source and flags, so an edited source is never
run stale. Without a build (no compiler, another environment) every conv runs the pure-PyTorch
reference in :mod:`sft3d.train.sparse`, which gives the same values to float rounding.

``$SFT3D_CPU_KERNELS`` picks the backend: ``auto`` (default: the kernels on CPU tensors when built),
``torch`` (always the references), ``cpp`` (the kernels, an error when they are not built).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import sys
from functools import cache
from pathlib import Path
from types import ModuleType

SOURCE = Path(__file__).resolve().parent / "csrc" / "cpu_kernels.cpp"
# -fno-math-errno -fno-trapping-math: the `omp simd` loops then call glibc's vector exp / log1p
# (libmvec), see the source; neither licence changes a result (no errno read, no trap set)
CFLAGS = ("-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-fno-trapping-math")
LDFLAGS = ("-fopenmp", "-lmvec")
BACKENDS = ("auto", "torch", "cpp")


class KernelUnavailable(RuntimeError):
    """``SFT3D_CPU_KERNELS=cpp`` but the kernel is not built (or does not load)."""


@cache
def module_name() -> str:
    """``sft3d_kernels_<hash>``: the hash of the source, the flags and the torch version it builds against."""
    import torch

    h = hashlib.sha256(SOURCE.read_bytes())
    h.update(repr((CFLAGS, LDFLAGS, torch.__version__)).encode())
    return f"sft3d_kernels_{h.hexdigest()[:12]}"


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
    for stale in build_root().glob("sft3d_kernels_*"):  # builds of older sources: never loaded again
        if stale.name != name and stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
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
    """``$SFT3D_CPU_KERNELS``, checked."""
    value = os.environ.get("SFT3D_CPU_KERNELS", "auto") or "auto"
    if value not in BACKENDS:
        raise ValueError(f"SFT3D_CPU_KERNELS={value!r}: use one of {', '.join(BACKENDS)}")
    return value


def kernel() -> ModuleType | None:
    """The loaded kernel module when the backend asks for it (None: run the reference)."""
    choice = backend()
    if choice == "torch":
        return None
    mod = _loaded()
    if mod is None and choice == "cpp":
        raise KernelUnavailable(
            f"SFT3D_CPU_KERNELS=cpp but the C++ CPU kernels are not built at {built_library()}: "
            "run `python -m sft3d.train.cpu_kernels build` (make setup does)"
        )
    return mod


def for_tensor(t) -> ModuleType | None:
    """The kernels for a non-empty float32 / float64 CPU tensor when the backend asks for them, else None."""
    import torch

    if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64) or t.numel() == 0:
        return None
    return kernel()


def active(device: str) -> str:
    """``"cpp"`` or ``"torch"``: what the convs of a model on ``device`` run (CUDA: always torch)."""
    return "cpp" if str(device).startswith("cpu") and kernel() is not None else "torch"


def describe() -> str:
    """One line: which backend CPU convs use here."""
    choice = backend()
    if choice == "torch":
        return "CPU kernels: pure PyTorch (SFT3D_CPU_KERNELS=torch)"
    if _loaded() is not None:
        return f"CPU kernels: C++ {built_library()}"
    return f"CPU kernels: pure PyTorch, slower (no C++ build at {built_library()}; make setup builds it)"


def main(argv: list[str]) -> int:
    if argv[:1] == ["build"]:
        try:
            path = build(verbose="-v" in argv)
        except Exception as e:  # a missing compiler is not fatal: the reference conv runs instead
            print(
                f"sft3d: the C++ CPU kernels did not build ({type(e).__name__}: {str(e).splitlines()[0]}); "
                "training and inference use the pure-PyTorch code",
                file=sys.stderr,
            )
            return 0 if "--optional" in argv else 1
        print(f"sft3d CPU kernels: {path}")
        return 0
    if argv[:1] == ["status"]:
        print(describe())
        return 0
    print("usage: python -m sft3d.train.cpu_kernels build [-v] [--optional] | status", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
