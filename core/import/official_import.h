// `hvr import official`: checkpoints written by the original PyTorch code (torch zip format, any
// device tag) -> hvr assets, without Python.
#pragma once
#include <map>
#include <string>

#include "core/base/tensor.h"
#include "core/hand/hand_model.h"

namespace hvr {

// latest.tar ({'iter', 'network', 'optimizer'}) or a bare state_dict -> avatar tensors (weight norm
// folded) + metadata (defaults of the reference configs, then `overrides`). Validated as an Avatar.
TensorFile importOfficialAvatar(const std::string& path,
                                const std::map<std::string, std::string>& overrides);

// pairof.ckpt ({'state_dict': ...}, keys with or without a module prefix) -> PairOF weights keyed
// part_encoder.* / local_encoder.* / decoder.* (and partitioner.*, connect when present).
TensorFile importPairofCheckpoint(const std::string& path);

// lbs_weights.pth (a bare (V,16) tensor) -> the MANO-HD model of `base` with these skinning
// weights.
HandModel importLbsWeights(const std::string& path, const HandModel& base, int levels = 2);

// Metadata keys an avatar understands (for --set / --config validation).
const std::vector<std::string>& avatarMetadataKeys();

}  // namespace hvr
