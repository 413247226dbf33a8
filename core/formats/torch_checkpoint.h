// PyTorch zip checkpoints (torch.save, format >= 1.6): the archive, its data.pkl through the
// restricted pickle reader, storages resolved by key whatever their device tag.
#pragma once
#include <string>

#include "core/base/tensor.h"
#include "core/formats/pickle.h"

namespace hvr {

PyRef loadTorchCheckpoint(const std::string& path);
PyRef loadTorchCheckpointBytes(std::vector<uint8_t> bytes, const std::string& name);

// A dict of name -> tensor (a state_dict) as a TensorFile; keys may be filtered by prefix, which is
// stripped. Non-tensor values are skipped.
TensorFile stateDictToTensorFile(const PyRef& dict, const std::string& what,
                                 const std::string& prefix = "");

}  // namespace hvr
