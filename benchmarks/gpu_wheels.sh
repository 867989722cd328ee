#!/usr/bin/env bash
# Wheels the GPU device machine lacks (it has PyTorch, NumPy, SciPy and Pillow but no package index), split in
# three folders that fit beside the two Warp parts of ../shared/gpu/pack-warp.sh in 64 MiB calls:
#   .whl/lx  (lxml for yourdfpy, six, tqdm)       carry with .gpu/1
#   .whl/mpl (matplotlib and its needs)           carry with .gpu/2
#   .whl/cv  (opencv-python-headless, pytest)     carry alone, then install all three and run:
#     call 1 [".gpu/1", ".whl/lx"]:  bash .gpu/1/stash.sh && mkdir -p /root/whl && cp .whl/lx/*.whl /root/whl/
#     call 2 [".gpu/2", ".whl/mpl"]: cp .whl/mpl/*.whl /root/whl/ && bash .gpu/2/unpack.sh
#     call 3 [".whl/cv"]:            cp .whl/cv/*.whl /root/whl/ && python3 -m pip install -q --no-index --no-deps \
#                                      --no-compile --upgrade --target /tmp/site /root/whl/*.whl \
#                                      && export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh core
# Run from the project root: bash benchmarks/gpu_wheels.sh
set -euo pipefail
[ -e .git ] || { echo "run from the project root" >&2; exit 2; }
ex="$(git rev-parse --git-path info/exclude)"
grep -qx '/.whl/' "$ex" 2>/dev/null || echo '/.whl/' >> "$ex"
get() {
  local dir="$1"; shift
  mkdir -p ".whl/$dir"
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_26_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d ".whl/$dir" "$@"
}
get lx lxml six tqdm
get mpl matplotlib contourpy cycler fonttools kiwisolver pyparsing python-dateutil
get cv "opencv-python-headless==4.11.0.86" pytest pluggy iniconfig pygments
du -sh .whl/*
