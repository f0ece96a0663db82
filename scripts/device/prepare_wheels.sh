#!/bin/bash
# Run HERE (not on the device): fetch the Python 3.12 wheels the GPU machine lacks (it has torch,
# numpy, scipy, tqdm, tensorboard, imageio; not mujoco, mujoco-warp or warp-lang) into .whl/,
# split into parts that fit beside the repository in one device call (64 MiB per call in all).
#   bash scripts/device/prepare_wheels.sh [PART_MB]
# warp-lang 1.19.0 alone is a 149 MB wheel, so it travels over several calls: see check.sh.
# What travels is every tracked or unignored file present in the working tree, so to make room
# set the checkpoints aside for the device calls (the GPU checks do not read them):
#   git ls-files '*.pt' | xargs rm    ...device calls...    git checkout -- '*.pt'
set -euo pipefail
cd "$(dirname "$0")/../.."
part_mb=${1:-}
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
rm -rf .whl && mkdir -p .whl/parts
plat=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp "${plat[@]}" -d .whl/wheels \
    mujoco==4.0.1 mujoco-core==4.0.1 mujoco-warp==4.0.0 warp-lang==1.19.0 \
    etils==1.13.0 glfw pyopengl absl-py
repo_bytes=$(git ls-files -z --cached --others --exclude-standard \
    | xargs -0 -I{} sh -c 'test -f "{}" && stat -c %s "{}"' | paste -sd+ | bc)
repo_mb=$(( repo_bytes / 1048576 + 1 ))
[ -n "$part_mb" ] || part_mb=$(( 62 - repo_mb ))
if [ "$part_mb" -lt 8 ]; then
    echo "the tracked tree is ${repo_mb} MiB: only ${part_mb} MiB per call are left for wheels" >&2
    exit 2
fi
tar -cf - -C .whl wheels | split -b "${part_mb}M" -d - .whl/parts/wheels.tar.
rm -rf .whl/wheels
ls .whl/parts | sed 's/^/  /'
echo "repository ${repo_mb} MiB; $(ls .whl/parts | wc -l) part(s) of <= ${part_mb} MiB:" \
     "one device call per part, back to back (a machine stays warm 30 s)"
