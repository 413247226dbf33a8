// InterHand2.6M input for batch jobs: the four annotation JSONs -> per-frame network inputs with
// the reference conventions (handavatar-reference.md section 10): hands_mean added (from the user's
// own MANO model), the root rotated into the camera, Th from the wrist joint, the square bbox x1.3
// crop to 256x256 with matching intrinsics, and the ray box from the posed original MANO. Left
// hands (hand_type "left", the "left" MANO parameters, wrist joint 41): MANO_LEFT is the mirror
// image of MANO_RIGHT (x -> -x), so the left hand's hands_mean is the right one's with the y and z
// of every axis-angle negated, and its posed geometry (wrist, ray box) is the mirror image of the
// right model posed with the mirrored pose (mirrorInput). Renderers then draw it from a right
// avatar by mirroring.
#pragma once
#include <nlohmann/json_fwd.hpp>

#include <string>
#include <vector>

#include "core/geometry/camera.h"
#include "core/hand/hand_model.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"

namespace hvr {

struct InterHandOptions {
  std::string annotations;  // folder with
                            // InterHand2.6M_<split>_{data,camera,joint_3d,MANO_NeuralAnnot}.json
  std::string split = "test";
  // substring of file_name, e.g. "Capture0/ROM03_RT_No_Occlusion/" (empty = all)
  std::string subject;
  std::string camera;  // only this camera id (empty = all)
  int every = 1;       // keep every n-th frame of the filtered list
  bool right = true,
       // which annotations' hand_type to keep ("interacting" crops hold both: skipped)
      left = true;
  void keepHands(
      const std::string& which) {  // "right", "left" or "both" (the caller has checked the word)
    right = which != "left";
    left = which != "right";
  }
  int size = 256;
  float scale = 10.f;  // network units per metre (the avatar's scale)
  // each frame keeps the original MANO mesh it was placed by (InterHandFrame::mesh)
  bool keepMesh = false;
};

struct InterHandFrame {
  std::string fileName;
  int64_t imageId = 0;
  // hand_type; a left hand's input and parameters are the real (left) world's
  Side side = Side::Right;
  FrameInput input;  // pose45 flat-relative (without the +0.01), camera-relative root, in the
                     // hand's own convention
  NeuralRenderParams params;  // K (cropped), Th, ray box; reference sampling
  // The full image and its crop: u_crop = cropScale * (u_image - cropCenter.x) + size / 2 (same for
  // v).
  Mat3f imageK = Mat3f::Identity();  // intrinsics of the full image (camera = network frame + Th)
  int imageWidth = 0, imageHeight = 0;
  float cropScale = 1.f;
  Eigen::Vector2f cropCenter = Eigen::Vector2f::Zero();
  // With keepMesh: the original MANO posed with the frame's betas and pose (a left hand as the
  // right model's mirror image), sealed, in the camera frame in metres, and its faces.
  MatX3f mesh;
  MatX3i meshFaces;
  // The full image's camera (imageK, the image size; at the camera frame's origin).
  Camera imageCamera() const {
    Camera c;
    c.fx = imageK(0, 0);
    c.fy = imageK(1, 1);
    c.cx = imageK(0, 2);
    c.cy = imageK(1, 2);
    c.width = imageWidth;
    c.height = imageHeight;
    return c;
  }
};

std::vector<InterHandFrame> loadInterHand(const InterHandOptions& opt, const HandModel& mano);
// The same from the four documents already parsed (what: how errors name them); every error is an
// hvr::Error naming the file and the field.
std::vector<InterHandFrame> interHandFrames(const InterHandOptions& opt, const HandModel& mano,
                                            const nlohmann::json& data,
                                            const nlohmann::json& camera,
                                            const nlohmann::json& joint3d,
                                            const nlohmann::json& manoNeuralAnnot,
                                            const std::string& what);

}  // namespace hvr
