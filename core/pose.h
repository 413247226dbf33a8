// Hand pose and camera parameters as clients send them (JSON documented in docs/formats.md).
#pragma once
#include <Eigen/Core>
#include <string>
#include <vector>

#include "core/hand_model.h"

namespace hvr {

enum class PoseConvention { FlatRelative, MeanRelative };

struct HandPose {
  std::vector<float> hand;        // 45 axis-angles of joints 1..15 (empty when PCA is used)
  std::vector<float> pca;         // optional PCA coefficients (<= 45)
  PoseConvention convention = PoseConvention::FlatRelative;
  Vec3f global_orient = Vec3f::Zero();
  Vec3f transl = Vec3f::Zero();
  std::vector<float> betas;       // any length <= model betas; missing = 0
  Side side = Side::Right;        // "side": "left" renders a left hand (from a right avatar: mirrored)

  // Checks lengths and finiteness; errors name the field.
  void validate(const std::string& what = "pose") const;
  // Flat-hand relative 16x3 axis-angles (root first) for `m` (applies PCA and hands_mean).
  Eigen::Matrix<float, 16, 3, Eigen::RowMajor> fullPose(const HandModel& m) const;
  Eigen::VectorXf betaVector(const HandModel& m) const;
  // What a neural avatar takes: 45 flat-relative axis-angles; PCA, the mean-relative convention (an avatar
  // stores no hands_mean) and non-zero betas (its shape is fitted, not parametric) are errors saying why.
  void checkForAvatar(const std::string& what = "pose") const;

  static HandPose fromJson(const std::string& text, const std::string& what = "pose");
  static HandPose load(const std::string& path);
};

// Model m posed by p and sealed (metres, the seal vertex last; *faces gets the sealed faces). A pose of
// the other hand than the model's (p.side != m.side) is the mirror image of the model in the mirrored pose
// (axis-angles (x, -y, -z), translation x negated; PCA coefficients and the mean-relative convention
// unchanged, since the other hand's hands_mean and PCA basis are the model's mirrored), mirrored back:
// x -> -x, faces rewound; *mirrored says so. (MANO_LEFT is MANO_RIGHT's mirror image, so a right model
// poses a left hand exactly.)
MatX3f posedHandMesh(const HandModel& m, const HandPose& p, MatX3i* faces, bool* mirrored = nullptr);

}  // namespace hvr
