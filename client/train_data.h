// Training-data commands of the hvr CLI: `hvr inside` (mesh inside tests for PairOF labels), `hvr
// synth` (ground-truth frames for InterHand-layout annotations), `hvr masks` (hand masks of a real
// capture from its MANO fits) and `hvr prepare` (crops + the shaded samples of an avatar with fixed
// geometry, the input of tools/hvrtools/fit_avatar.py).
#pragma once
#include <CLI/CLI.hpp>

#include "core/data/synth.h"

namespace hvr::client {

class TrainDataCommands {
 public:
  void add(CLI::App& app);
  // Runs the parsed command; false when none of these commands was given.
  bool run(int* rc);

 private:
  CLI::App *synth_ = nullptr, *prepare_ = nullptr, *inside_ = nullptr, *masks_ = nullptr;
  std::string root_, hand_, base_, avatar_, out_, splits_ = "train,val", hands_ = "right";
  int size_ = 256, supersample_ = 2, every_ = 1;
  float keyWeight_ = SynthOptions{}.keyWeight;
  std::string keyFrame_ = "camera";
  std::string keyDirection_;  // empty: SynthOptions' default for the frame
  float shadeThreshold_ = 1e-4f;
};

}  // namespace hvr::client
