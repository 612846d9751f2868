#!/usr/bin/env bash
# Installs every Debian 12 package roadcalib needs to build, test and run.
# Idempotent: installs only what is missing, and runs `apt-get update` once, only when it must.
set -euo pipefail

PACKAGES=(
  build-essential cmake pkg-config git ca-certificates
  protobuf-compiler protobuf-compiler-grpc libprotobuf-dev libgrpc++-dev libgrpc-dev
  libabsl-dev libeigen3-dev libopencv-dev libpcl-dev libgeographiclib-dev
  libyaml-cpp-dev libgtest-dev libgmock-dev libbenchmark-dev
  openssl libssl-dev
  python3 python3-grpcio python3-protobuf python3-numpy python3-pytest
  python3-yaml yamllint python3-sklearn
)
# `kubectl kustomize` for the deploy manifests' test: Debian's kubernetes-client, unless a kubectl
# from elsewhere is already installed (Google's `kubectl` package owns /usr/bin/kubectl too).
command -v kubectl >/dev/null || PACKAGES+=(kubernetes-client)

missing=()
for p in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi

echo "bootstrap: installing ${#missing[@]} missing packages: ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if ! command -v sudo >/dev/null; then
    echo "bootstrap: run as root (or install sudo) to install: ${missing[*]}" >&2
    exit 1
  fi
  SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
echo "bootstrap: done"
