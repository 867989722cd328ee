"""Every Warp kernel of wbp compiles for CUDA (sm_90, the H100 and H200), with or without a GPU.

Warp generates the CUDA source and compiles it with its bundled NVRTC, which needs no driver, so a
code-generation or compile error on the CUDA path (the tiled reductions the CPU launches do not use, among
others) fails here, on the CPU machines of CI, and not first on a GPU. The compilation runs in a child
process: it sets module options (the tiled kernels' block dimension) that this process's launches must not
see.
"""

import importlib
import inspect
import itertools
import os
import pkgutil
import subprocess
import sys

import pytest
import warp as wp

ARCH = 90


def nvrtc_archs() -> set[int]:
    import warp._src.context as context

    return set(getattr(context.runtime, "nvrtc_supported_archs", set()))


def kernel_modules() -> list[tuple[str, object]]:
    """(name, Warp module) of every kernel module of ``wbp.kernels`` and every variant of its factories."""
    import wbp.kernels
    from wbp.messages import DEFAULT_BLOCK_DIM as MESSAGE_BLOCK_DIM
    from wbp.unary import DEFAULT_BLOCK_DIM_CUDA

    # Block dimension the CUDA launchers give each factory's tiled variant.
    tiled_block = {"make_unary_kernel": DEFAULT_BLOCK_DIM_CUDA, "make_message_kernel": MESSAGE_BLOCK_DIM}
    out = []
    for info in pkgutil.iter_modules(wbp.kernels.__path__):
        mod = importlib.import_module(f"wbp.kernels.{info.name}")
        if any(isinstance(v, wp.Kernel) and v.module.name == mod.__name__ for v in vars(mod).values()):
            out.append((info.name, mod))
        for fname, factory in vars(mod).items():
            if not (fname.startswith("make_") and fname.endswith("_kernel") and callable(factory)):
                continue
            params = list(inspect.signature(factory).parameters.values())
            assert all(p.annotation in (bool, "bool") for p in params), f"{fname}: only bools are enumerated"
            names = [p.name for p in params]
            assert "tiled" not in names or fname in tiled_block, f"{fname}: give its tiled block dimension"
            for values in itertools.product((False, True), repeat=len(params)):
                kwargs = dict(zip(names, values, strict=True))
                kernel = factory(**kwargs)
                if kwargs.get("tiled"):
                    kernel.module.options["block_dim"] = tiled_block[fname]
                label = ",".join(f"{k}={int(v)}" for k, v in kwargs.items())
                out.append((f"{fname}({label})", kernel.module))
    return out


def compile_all(out_dir: str) -> int:
    """Compile every kernel for sm_``ARCH``; print one line per module; return the number of failures."""
    from wbp import quiet_warp

    quiet_warp()
    wp.init()
    failures = 0
    for name, module in kernel_modules():
        try:
            wp.compile_aot_module(module, arch=ARCH, module_dir=os.path.join(out_dir, name), use_ptx=True)
            print(f"ok {name}")
        except Exception as e:  # every failure is reported, not only the first
            failures += 1
            print(f"FAILED {name}: {type(e).__name__}: {e}")
    return failures


@pytest.mark.skipif(ARCH not in nvrtc_archs(), reason=f"this Warp build's NVRTC cannot compile for sm_{ARCH}")
def test_every_kernel_compiles_for_cuda(tmp_path):
    proc = subprocess.run(
        [sys.executable, __file__, str(tmp_path)], capture_output=True, text=True, timeout=600, check=False
    )
    print(proc.stdout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    compiled = [line for line in proc.stdout.splitlines() if line.startswith("ok ")]
    # The CUDA-only shapes: the unary's and the messages' tiled block reductions.
    assert "ok make_unary_kernel(use_depth=1,tiled=1)" in compiled, proc.stdout
    assert "ok make_message_kernel(subsampled=1,tiled=1)" in compiled, proc.stdout
    ptx = [f for _, _, files in os.walk(tmp_path) for f in files if f.endswith(f".sm{ARCH}.ptx")]
    assert len(ptx) == len(compiled), (ptx, compiled)


if __name__ == "__main__":
    sys.exit(1 if compile_all(sys.argv[1]) else 0)
