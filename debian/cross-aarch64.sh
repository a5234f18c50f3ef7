#!/usr/bin/env bash
# Cross-builds relocd for aarch64-unknown-linux-gnu (Raspberry Pi 5, Jetson) on an x86-64
# Debian 12 machine, then runs it under qemu-aarch64: `params check`, and `model info`, which
# loads the descriptor network on the aarch64 ONNX Runtime of the PyPI wheel and runs it once
# on a test image (the unit-length check at load).
#
#   debian/cross-aarch64.sh [SYSROOT]     (default SYSROOT: ../arm64-sysroot beside the checkout)
#
# Debian 12 cannot co-install libopencv-dev:arm64 with the amd64 one (multiarch: apt removes
# the amd64 OpenCV packages), so the arm64 libraries and headers come from a sysroot that
# debootstrap unpacks (no arm64 code runs to make it). Needs root for apt and debootstrap, and
# the rustup target (`rustup target add aarch64-unknown-linux-gnu`). docs/deployment.md gives
# what it printed here.
set -euo pipefail
cd "$(dirname "$0")/.."
SYSROOT=$(realpath -m "${1:-../arm64-sysroot}")
TARGET=aarch64-unknown-linux-gnu
MULTIARCH=aarch64-linux-gnu
OPENCV_MODULES=core,imgproc,features2d,calib3d,imgcodecs,flann

echo "cross: host packages"
# qemu-user 7.2 of Debian 12 runs relocd, but ONNX Runtime's CPU probe (cpuinfo) crashes on the
# host's x86 /proc/cpuinfo there; qemu 10 (bookworm-backports) emulates an aarch64 one.
BACKPORTS=/etc/apt/sources.list.d/relocd-cross-backports.list
if ! apt-cache policy qemu-user | grep -q backports; then
  echo "deb http://deb.debian.org/debian bookworm-backports main" > "$BACKPORTS"
  apt-get update -q >/dev/null
fi
DEBIAN_FRONTEND=noninteractive apt-get install -y -q gcc-$MULTIARCH g++-$MULTIARCH debootstrap >/dev/null
DEBIAN_FRONTEND=noninteractive apt-get install -y -q -t bookworm-backports qemu-user >/dev/null
rustup target list --installed | grep -qx $TARGET || rustup target add $TARGET

if [ ! -f "$SYSROOT/usr/include/opencv4/opencv2/core.hpp" ]; then
  echo "cross: arm64 sysroot with OpenCV in $SYSROOT (debootstrap, first stage only)"
  includes=$(echo "$OPENCV_MODULES" | sed "s/\([a-z0-9]*\)/libopencv-\1-dev/g"),libstdc++-12-dev,libc6-dev
  debootstrap --foreign --arch=arm64 --variant=minbase --include="$includes" bookworm "$SYSROOT" \
    http://deb.debian.org/debian >/dev/null
  # The first stage only downloads the extra packages: unpack them (nothing arm64 is run).
  for d in "$SYSROOT"/var/cache/apt/archives/*.deb; do dpkg-deb -x "$d" "$SYSROOT"; done
fi

LIBS="$SYSROOT/usr/lib/$MULTIARCH"
# What the packages' postinst would have made with update-alternatives (BLAS and LAPACK, which
# OpenCV's core links).
for alt in blas/libblas.so.3 lapack/liblapack.so.3; do
  [ -e "$LIBS/$(basename $alt)" ] || ln -s "$alt" "$LIBS/$(basename $alt)"
done
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=$MULTIARCH-gcc
# --sysroot: the arm64 libc linker scripts name /lib/... paths that only mean the sysroot there.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C link-arg=--sysroot=$SYSROOT -C link-arg=-Wl,-rpath-link,$LIBS -C link-arg=-Wl,-rpath-link,$SYSROOT/lib/$MULTIARCH"
export CC_aarch64_unknown_linux_gnu=$MULTIARCH-gcc
export CXX_aarch64_unknown_linux_gnu=$MULTIARCH-g++
# cvconfig.h (what the opencv crate reads the build features from) is in the multiarch folder.
export OPENCV_INCLUDE_PATHS="$SYSROOT/usr/include/$MULTIARCH/opencv4,$SYSROOT/usr/include/opencv4"
export OPENCV_LINK_PATHS="$LIBS"
export OPENCV_LINK_LIBS=$(echo "$OPENCV_MODULES" | sed "s/\([a-z0-9]*\)/opencv_\1/g")
export BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu="--target=$MULTIARCH"
echo "cross: cargo build --release --target $TARGET"
start=$SECONDS
cargo build --release --locked --target $TARGET --bin relocd
echo "cross: built in $((SECONDS - start)) s: $(file -b target/$TARGET/release/relocd | cut -d, -f1-2)"

# The aarch64 ONNX Runtime library of the same wheel the .venv holds.
ORT_VERSION=$(.venv/bin/python -c "import onnxruntime; print(onnxruntime.__version__)")
ORT_DIR=build/cross/onnxruntime-$ORT_VERSION-aarch64
if [ ! -d "$ORT_DIR" ]; then
  .venv/bin/python -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: \
    --platform manylinux_2_28_aarch64 --platform manylinux_2_27_aarch64 --platform manylinux2014_aarch64 --python-version 3.11 "onnxruntime==$ORT_VERSION" -d build/cross/wheels
  mkdir -p "$ORT_DIR"
  .venv/bin/python - build/cross/wheels "$ORT_DIR" <<'PY'
import pathlib, sys, zipfile
wheels, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
wheel = next(w for w in wheels.glob("onnxruntime-*aarch64*.whl"))
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if "/capi/libonnxruntime.so" in name:
            (out / "libonnxruntime.so").write_bytes(z.read(name))
PY
fi

run() { echo "+ qemu-aarch64 relocd $*"; ORT_DYLIB_PATH=$PWD/$ORT_DIR/libonnxruntime.so \
  qemu-aarch64 -L "$SYSROOT" target/$TARGET/release/relocd "$@"; }
echo "cross: $(qemu-aarch64 --version | head -1)"
run --version
run params check params/default.yaml
time run model info --json | tail -1
echo "cross: the aarch64 binary ran params check and the descriptor network under qemu"
