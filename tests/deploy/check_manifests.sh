#!/usr/bin/env bash
# Checks the deployment files (Dockerfile, deploy/): every kustomize target renders, the sources and
# the rendered output pass yamllint (deploy/.yamllint), and check_manifests.py checks the kinds,
# their required fields and their cross-references, the docker-compose file and the Dockerfile.
#
#   tests/deploy/check_manifests.sh [BUILD_DIR]      # BUILD_DIR (default build/): whose bin/ the
#                                                    # Dockerfile's runtime packages are checked against
#   KUBECTL="kubectl /path/to/other/kubectl" tests/deploy/check_manifests.sh   # several kubectls
#
# Needs kubectl (`kubectl kustomize`), yamllint, /usr/bin/python3 with python3-yaml: all installed
# by scripts/bootstrap.sh. Exits non-zero on the first failing step.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
build_dir="${1:-${ROADCALIB_BINARY_DIR:-$root/build}}"
[ -d "$build_dir" ] && build_dir="$(cd "$build_dir" && pwd)"
cd "$root"
read -r -a kubectls <<<"${KUBECTL:-kubectl}"
python=/usr/bin/python3
bin_dir="$build_dir/bin"
checker="$root/tests/deploy/check_manifests.py"

fail() { echo "check_manifests: FAIL: $*" >&2; exit 1; }
for tool in "${kubectls[@]}" yamllint "$python"; do
  command -v "$tool" >/dev/null || fail "$tool not found (scripts/bootstrap.sh installs it)"
done
"$python" -c 'import yaml' 2>/dev/null || fail "python3-yaml missing (scripts/bootstrap.sh installs it)"

out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

echo "== yamllint -c deploy/.yamllint --strict deploy/"
yamllint -c deploy/.yamllint --strict deploy/ || fail "yamllint of deploy/"
echo "   ok"

targets=(deploy/base)
for d in deploy/overlays/*/; do targets+=("${d%/}"); done
[ ${#targets[@]} -ge 3 ] || fail "expected deploy/base and at least two overlays, found: ${targets[*]}"

n=0
for kubectl in "${kubectls[@]}"; do
  version="$("$kubectl" version --client 2>/dev/null | head -2 | tr '\n' ' ' || true)"
  for target in "${targets[@]}"; do
    name="$(basename "$target")"
    n=$((n + 1))
    rendered="$out/$n-$name.yaml"
    echo "== $kubectl kustomize $target   [$version]"
    if ! "$kubectl" kustomize "$target" >"$rendered" 2>"$out/err"; then
      cat "$out/err" >&2
      fail "$kubectl kustomize $target"
    fi
    # Deprecation warnings of newer kustomize versions (`bases`, `patchesStrategicMerge`, kept for
    # Debian 12's kustomize v2.0.3) are shown, not fatal.
    sed 's/^/   stderr: /' "$out/err"
    kinds="$(grep '^kind:' "$rendered" | awk '{print $2}' | sort | uniq -c | awk '{print $1 " " $2}' | paste -sd, - | sed 's/,/, /g')"
    echo "   rendered $(grep -c '^kind:' "$rendered") objects: $kinds"
    echo "== yamllint rendered $name"
    yamllint -c deploy/.yamllint --strict "$rendered" || fail "yamllint of the rendered $target"
    echo "   ok"
    echo "== schema check of rendered $name"
    "$python" "$checker" manifests "$name" "$rendered" || fail "schema check of $target"
  done
done

echo "== docker-compose file"
"$python" "$checker" compose deploy/docker-compose.yaml || fail "deploy/docker-compose.yaml"

echo "== Dockerfile"
"$python" "$checker" dockerfile Dockerfile .dockerignore \
  "$bin_dir/roadcalib-server" "$bin_dir/roadcalib" || fail "Dockerfile"

echo "check_manifests: all passed (${#targets[@]} targets x ${#kubectls[@]} kubectl, compose, Dockerfile)"
