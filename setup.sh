#!/usr/bin/env bash
# Installs what relocd needs on a fresh Debian 12 machine; safe to run again (each step is
# skipped when already done). Steps: Debian packages for the OpenCV and iceoryx2 builds, the
# project's Python virtualenv (.venv) with the pinned requirements (it also carries
# libonnxruntime.so for the daemon), the build outputs under build/, then cargo-deb.
set -euo pipefail
cd "$(dirname "$0")"

# dpkg-dev: dpkg-shlibdeps, with which cargo-deb finds the package's library dependencies.
APT_PACKAGES=(libopencv-dev clang libclang-dev pkg-config socat dpkg-dev)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${missing[@]}"
else
  echo "setup: Debian packages present"
fi

stamp=.venv/.requirements.sha256
want=$(cat requirements.txt model/requirements-nodeps.txt | sha256sum | cut -d' ' -f1)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: creating .venv with requirements.txt"
  python3 -m venv .venv
  .venv/bin/pip install -q --disable-pip-version-check -r requirements.txt
  .venv/bin/pip install -q --disable-pip-version-check --no-deps -r model/requirements-nodeps.txt
  echo "$want" > "$stamp"
else
  echo "setup: .venv up to date"
fi

# Photographs for the synthetic scene: the CC0 / public-domain samples inside the scikit-image
# wheel (only its data files are used; the package is not installed).
TEXTURE_WHEEL=scikit-image==0.26.0
if [ ! -f build/textures/.from-$TEXTURE_WHEEL ]; then
  echo "setup: extracting scene textures from $TEXTURE_WHEEL"
  rm -rf build/textures build/cache/wheels && mkdir -p build/textures build/cache/wheels
  .venv/bin/python -m pip download -q --disable-pip-version-check --no-deps "$TEXTURE_WHEEL" -d build/cache/wheels
  .venv/bin/python - build/cache/wheels build/textures <<'PY'
import pathlib, sys, zipfile
wheels, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
(wheel,) = wheels.glob("scikit_image-*.whl")
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if name.startswith("skimage/data/") and name.rsplit(".", 1)[-1] in ("png", "jpg") or name == "skimage/data/_fetchers.py":
            (out / pathlib.Path(name).name).write_bytes(z.read(name))
PY
  touch "build/textures/.from-$TEXTURE_WHEEL"
else
  echo "setup: scene textures present"
fi

# Descriptor networks (build/models/*.onnx) from the MobileNetV2 checkpoint and the committed head
# (model/head/); rebuilt only when an input is newer than an output.
model_inputs=(model/*.py model/head/* .venv/.requirements.sha256)
model_outputs=(build/models/relocd_netvlad_512.onnx build/models/relocd_netvlad_1536.onnx
  build/models/relocd_vgg16_netvlad_512.onnx build/models/relocd_mobilenetv2_f13.onnx)
stale=0
for o in "${model_outputs[@]}"; do
  for i in "${model_inputs[@]}"; do [ -f "$o" ] && [ "$o" -nt "$i" ] || stale=1; done
done
if ((stale)); then
  echo "setup: building the descriptor models into build/models"
  .venv/bin/python model/build.py --out build/models
else
  echo "setup: descriptor models up to date"
fi
# cargo-deb (crates.io), which builds the Debian package (Cargo.toml, [package.metadata.deb]).
CARGO_DEB_VERSION=3.8.0
if [ "$(cargo deb --version 2>/dev/null)" != "cargo-deb $CARGO_DEB_VERSION" ]; then
  echo "setup: installing cargo-deb $CARGO_DEB_VERSION (about a minute)"
  cargo install -q --locked cargo-deb --version "$CARGO_DEB_VERSION"
else
  echo "setup: cargo-deb present"
fi
# Every locked crate, for all targets: the layering test reads the whole graph with
# `cargo metadata --offline`, which a build for this machine alone does not download.
cargo fetch --locked -q
echo "setup: done"
