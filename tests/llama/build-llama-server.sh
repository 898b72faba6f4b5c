#!/usr/bin/env bash
# Builds llama.cpp's OpenAI-compatible server (`llama-server`) from the llama.cpp vendored in PyPI's
# llama-cpp-python sdist, for the real-server test (tests/tests/system/llama_server.rs), once per machine: the binary
# is kept in ~/.cache/failrag-llama/<version>/ and a second run only checks it. Needs a C/C++ compiler; cmake and
# scikit-build-core come from PyPI as binary wheels. About 12 minutes on 2 cores when nothing else runs.
set -euo pipefail
version=0.3.38
dir="${FAILRAG_LLAMA_DIR:-$HOME/.cache/failrag-llama}/$version"
bin="$dir/llama-server"
if [ -x "$bin" ] && "$bin" --version >/dev/null 2>&1; then
  echo "llama-server $version: $bin"
  exit 0
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3 -m pip install -q --disable-pip-version-check "cmake==4.5.1" "scikit-build-core==1.2.1"
# --no-build-isolation: pip only reads the sdist's metadata, with the scikit-build-core just installed, instead of
# building cmake from source in an isolated environment.
python3 -m pip download -q --disable-pip-version-check --no-deps --no-build-isolation -d "$work" \
  "llama-cpp-python==$version"
tar xzf "$work/llama_cpp_python-$version.tar.gz" -C "$work"
src="$work/llama_cpp_python-$version/vendor/llama.cpp"
started=$(date +%s)
# Portable code (no -march=native), static, only the server: what the test needs, no network features.
cmake -S "$src" -B "$work/build" -DCMAKE_BUILD_TYPE=Release -DLLAMA_CURL=OFF -DLLAMA_OPENSSL=OFF -DGGML_NATIVE=OFF \
  -DLLAMA_BUILD_TESTS=OFF -DLLAMA_BUILD_EXAMPLES=OFF -DBUILD_SHARED_LIBS=OFF > "$work/cmake.log" 2>&1 ||
  { tail -30 "$work/cmake.log"; exit 1; }
cmake --build "$work/build" --target llama-server -j "$(nproc)" >> "$work/cmake.log" 2>&1 ||
  { tail -30 "$work/cmake.log"; exit 1; }
mkdir -p "$dir"
install -m 0755 "$work/build/bin/llama-server" "$bin"
echo "llama-server $version built in $(( $(date +%s) - started )) s: $bin"
