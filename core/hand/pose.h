// Hand pose and camera parameters as clients send them (JSON documented in docs/formats.md).
#pragma once
#include <Eigen/Core>
#include <string>
#include <vector>

#include "core/hand/hand_model.h"

namespace hvr {

enum class PoseConvention { FlatRelative, MeanRelative };

// What a pose's `transl` (metres) places. Mano (the default): smplx's MANO layer - transl is added
// to the layer's output, so the MANO model's own origin lands at transl and the hand where smplx
// puts it. MiddleMcp: the posed middle-finger MCP joint (the network frame's origin, HandAvatar's
// centre joint) lands at transl - what transl meant in hvr before, kept as "transl_origin":
// "middle_mcp".
enum class TranslOrigin { Mano, MiddleMcp };
const char* translOriginName(TranslOrigin o);
bool parseTranslOrigin(const std::string& s,
                       TranslOrigin* out);  // "mano" / "middle_mcp"; "" = mano

struct HandPose {
  std::vector<float> hand;  // 45 axis-angles of joints 1..15 (empty when PCA is used)
  std::vector<float> pca;   // optional PCA coefficients (<= 45)
  PoseConvention convention = PoseConvention::FlatRelative;
  Vec3f global_orient = Vec3f::Zero();
  Vec3f transl = Vec3f::Zero();
  TranslOrigin translOrigin = TranslOrigin::Mano;  // "transl_origin"
  std::vector<float> betas;                        // any length <= model betas; missing = 0
  Side side = Side::Right;  // "side": "left" renders a left hand (from a right avatar: mirrored)

  // Checks lengths and finiteness; errors name the field.
  void validate(const std::string& what = "pose") const;
  // Flat-hand relative 16x3 axis-angles (root first) for `m` (applies PCA and hands_mean).
  Eigen::Matrix<float, 16, 3, Eigen::RowMajor> fullPose(const HandModel& m) const;
  Eigen::VectorXf betaVector(const HandModel& m) const;
  // What a neural avatar takes: 45 flat-relative axis-angles; PCA, the mean-relative convention (an
  // avatar stores no hands_mean) and non-zero betas (its shape is fitted, not parametric) are
  // errors saying why.
  void checkForAvatar(const std::string& what = "pose") const;

  static HandPose fromJson(const std::string& text, const std::string& what = "pose");
  static HandPose load(const std::string& path);
};

// Model m posed by p and sealed (metres, the seal vertex last; *faces gets the sealed faces). A
// pose of the other hand than the model's (p.side != m.side) is the mirror image of the model in
// the mirrored pose (axis-angles (x, -y, -z), translation x negated; PCA coefficients and the
// mean-relative convention unchanged, since the other hand's hands_mean and PCA basis are the
// model's mirrored), mirrored back: x -> -x, faces rewound; *mirrored says so. (MANO_LEFT is
// MANO_RIGHT's mirror image, so a right model poses a left hand exactly.) transl is applied as
// p.translOrigin says (MiddleMcp: the posed joint 4 is moved to transl).
MatX3f posedHandMesh(const HandModel& m, const HandPose& p, MatX3i* faces,
                     bool* mirrored = nullptr);

}  // namespace hvr
