// `hvr import mano`: a user's own MANO_RIGHT.pkl / MANO_LEFT.pkl (Python-2 era pickle with numpy,
// chumpy and scipy objects) read with the restricted pickle reader -> a hand model in MANO layout.
#pragma once
#include <array>
#include <string>

#include "core/formats/pickle.h"
#include "core/hand/hand_model.h"

namespace hvr {

struct ManoImportOptions {
  std::array<int, 5> tipIds = {744, 333, 444, 555,
                               672};  // thumb, index, middle, ring, pinky (HandAvatar's table)
  std::string name, license = "MANO (MPI non-commercial licence; not for redistribution)";
  int forceSide = -1;  // -1: from the file name (LEFT/left) or the data; 0 right; 1 left
};

HandModel importManoPickle(const std::string& path, const ManoImportOptions& opt = {});
HandModel importManoPickleBytes(const std::vector<uint8_t>& bytes, const std::string& name,
                                bool left, const ManoImportOptions& opt);

// numpy arrays (ndarray reconstruct + BUILD state), chumpy Ch / Select and scipy CSC matrices ->
// Tensor.
Tensor pyToTensor(const PyRef& v, const std::string& what);

}  // namespace hvr
