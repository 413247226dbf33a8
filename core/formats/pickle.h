// A restricted pickle reader: the opcodes of protocols 0-5 that torch.save and Python-2 era pickles
// use, an allow-list of globals, memo / stack / nesting limits, and nothing that executes code. An
// unknown global, opcode or persistent id is an error naming it.
#pragma once
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "core/base/tensor.h"

namespace hvr {

struct PyObj;
using PyRef = std::shared_ptr<PyObj>;

struct PyObj {
  enum Kind {
    None,
    Bool,
    Int,
    Float,
    Str,
    Bytes,
    Tuple,
    List,
    Dict,
    Set,
    Global,
    Storage,
    TensorK,
    Object
  };
  Kind kind = None;
  int64_t i = 0;
  double f = 0;
  std::string s;                // Str/Bytes contents; Global: "module.name"; Storage: key
  std::vector<PyRef> items;     // Tuple/List/Set; Dict: key, value, key, value, ...
  PyRef callable, args, state;  // Object (a reduce of an allow-listed class) / BUILD state
  DType dtype = DType::F32;     // Storage
  int64_t numel = 0;            // Storage
  std::shared_ptr<Tensor> tensor;
  int depth = 0;

  const char* kindName() const;
  PyRef get(const std::string& key) const;  // Dict lookup by string key (nullptr if absent)
};

struct PickleOptions {
  size_t maxMemo = 1 << 22;
  size_t maxStack = 1 << 22;
  int maxDepth = 200;
  // Resolves a torch storage persistent id (key, dtype, numel) to its raw bytes.
  std::function<std::vector<uint8_t>(const std::string& key, DType dtype, int64_t numel)>
      loadStorage;
  std::vector<std::string> extraGlobals;  // further allowed "module.name" globals (kept as Objects)
};

PyRef loadPickle(const uint8_t* data, size_t size, const PickleOptions& opt,
                 const std::string& name);

}  // namespace hvr
