// The MANO-layout hand model and its forward pass (shape blend shapes, joints, Rodrigues, pose
// blend shapes, forward kinematics, LBS, translation), clean-room from the published algorithm.
#pragma once
#include <array>
#include <string>
#include <vector>

#include "core/base/tensor.h"
#include "core/base/types.h"

namespace hvr {

constexpr int kNumJoints = 16;
constexpr int kNumPoseFeatures = 135;  // 15 joints x 9 (R - I)
constexpr std::array<int, kNumJoints> kManoParents = {-1, 0, 1, 2,  0,  4, 5,  0,
                                                      7,  8, 0, 10, 11, 0, 13, 14};
extern const char* const kJointNames[kNumJoints];

enum class Side { Right, Left };
const char* sideName(Side s);

struct HandModel {
  std::string name, license;
  Side side = Side::Right;
  MatX3f v_template;  // (V,3) metres
  MatX3i faces;       // (F,3)
  MatXf weights;      // (V,16), rows sum to 1
  MatXf J_regressor;  // (16,V)
  MatXf shapedirs;    // (3V, B): row 3v+c, column b  == MANO (V,3,B)
  MatXf posedirs;     // (3V, 135): row 3v+c, column p == MANO (V,3,135)
  std::array<int, kNumJoints> parents = kManoParents;
  Eigen::VectorXf hands_mean;    // (45)
  MatXf hands_components;        // (45,45) rows = components
  std::array<int, 5> tip_ids{};  // vertex ids of the thumb, index, middle, ring, pinky tips
  std::vector<int> seal_loop;    // ordered wrist boundary loop (empty = mesh closed / unsealed)

  int numVertices() const { return int(v_template.rows()); }
  int numBetas() const { return int(shapedirs.cols()); }

  // Checks shapes, finite values, weight rows, parents-before-children; throws naming the array.
  void validate() const;

  TensorFile toTensorFile() const;
  static HandModel fromTensorFile(const TensorFile& f, const std::string& what = "hand model");
  static HandModel load(const std::string& path);
  void save(const std::string& path) const;
};

// Row-major (r x c) float matrix of a tensor (any dtype) and (F,3) face ids checked against V; the
// loaders of hand models, MANO pickles and avatars share them. Errors name `what`.
MatXf tensorToMatrix(const Tensor& t, int64_t rows, int64_t cols);
MatX3i tensorToFaces(const Tensor& t, int64_t numVertices, const std::string& what);

// Axis-angle -> rotation. `eps` is added to every component before taking the norm, as the
// reference does (1e-8); with eps = 0 a zero vector gives the identity.
Mat3f rodrigues(const Vec3f& r, float eps = 1e-8f);

struct HandPose;  // core/hand/pose.h

struct HandOutput {
  MatX3f vertices;  // (V,3), plus one seal vertex when sealed
  // 16 joints + 5 tips (thumb, index, middle, ring, pinky)
  Eigen::Matrix<float, 21, 3, Eigen::RowMajor> joints;
  std::array<Mat4f, kNumJoints> transforms;  // global bone transforms G_k (rotation, posed joint)
  std::array<Mat4f, kNumJoints> skinning;    // A_k = G_k with the rest joint removed
};

// Full 48-d pose (root + 15 joints, flat-hand relative), betas, translation.
HandOutput forwardHand(const HandModel& m,
                       const Eigen::Matrix<float, 16, 3, Eigen::RowMajor>& fullPose,
                       const Eigen::VectorXf& betas, const Vec3f& transl);

// The same from already shaped rest vertices (V,3) (shape blend shapes or a learned deformation).
HandOutput forwardShaped(const HandModel& m, const MatX3f& vShaped,
                         const Eigen::Matrix<float, 16, 3, Eigen::RowMajor>& fullPose,
                         const Vec3f& transl);

// The boundary loop of an open mesh from its topology (oriented so that a fan (c[i-1], c[i],
// centre) closes it consistently). Throws when the boundary is not exactly one simple loop.
std::vector<int> findBoundaryLoop(const MatX3i& faces, int numVertices);

// Appends the centre vertex (mean of the loop) and the fan faces.
void sealMesh(const std::vector<int>& loop, MatX3f* vertices, MatX3i* faces);

}  // namespace hvr
