#!/bin/bash
# Every C++ file of the tree is formatted as .clang-format says (Google style, 100 columns; the raw
# strings of test data may run longer). Fix with: clang-format -i --style=file FILES.
set -euo pipefail
src=${1:?usage: format.sh SOURCE_DIR}
cd "$src"
command -v clang-format >/dev/null || { echo "format.sh: clang-format is not installed (tools/setup.sh test installs it)"; exit 1; }
mapfile -t files < <(git ls-files '*.cpp' '*.h' 2>/dev/null | grep -v '^core/formats/tinygltf.h$' || true)
if [ ${#files[@]} -eq 0 ]; then  # not a git checkout (a source tarball): every C++ file under the layers
  mapfile -t files < <(find kernels core proto server client tests -name '*.cpp' -o -name '*.h' | grep -v 'tinygltf.h$')
fi
clang-format --dry-run --Werror --style=file "${files[@]}"
echo "format: ${#files[@]} files as .clang-format says"
