// Synthetic stand-ins built at test time (no MANO data): a disk mesh with MANO's counts
// (778 vertices, 1538 faces, one 16-edge boundary) and a hand model on it with random attributes.
#pragma once
#include <cstdint>

#include "core/hand/hand_model.h"

namespace hvr::test {

// Disk: a 16-gon fan around a centre, then 761 deterministic 1->3 triangle splits.
void makeDisk(MatX3f* v, MatX3i* f, uint32_t seed = 1);

// Hand model on the disk: each vertex weighted to 1..3 bones (rows sum to 1), regressor rows sum
// to 1, random shape and (optionally) pose blend shapes. Joints spread along the disk.
HandModel makeSyntheticHand(uint32_t seed = 1, bool poseBlendShapes = true, int betas = 10);

}  // namespace hvr::test
