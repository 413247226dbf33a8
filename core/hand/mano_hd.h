// MANO-HD builder: 1->4 midpoint subdivision (twice), endpoint-averaged attributes, zero regressor
// columns for new vertices, one umbrella smoothing pass on the final level, wrist loop from
// topology.
#pragma once
#include "core/hand/hand_model.h"

namespace hvr {

struct SubdivisionResult {
  MatX3i faces;
  std::vector<std::array<int, 2>> edges;  // endpoints of new vertex V_old + e
};
// One level of midpoint subdivision on the topology (edges in face order, 4 faces per face in the
// reference order (a,ab,ca), (ab,b,bc), (ca,ab,bc), (ca,bc,c)).
SubdivisionResult subdivideTopology(const MatX3i& faces, int numVertices);

// Replaces every vertex by the mean of itself and its one-ring (frozen copy; one step).
MatX3f umbrellaSmooth(const MatX3f& v, const MatX3i& faces);

HandModel buildManoHD(const HandModel& base, int levels = 2, bool smooth = true);

}  // namespace hvr
