// Synthetic training data: a procedural skin albedo on a hand model's rest template, ground-truth
// frames of that hand for InterHand2.6M-layout annotations (hvr synth), and the reference crop of a
// full image to the network's square input (hvr prepare).
#pragma once
#include <vector>

#include "core/data/interhand.h"
#include "core/hand/hand_model.h"
#include "core/image/image_io.h"
#include "core/render/mesh_render.h"

namespace hvr {

// Per-vertex albedo (linear 0..1) from the rest template: palm and back tones blended by the
// normal's side of the palm plane, darker flexion creases at the finger joints and two palm lines,
// nails on the back of the distal segments, and a faint low-frequency mottling. Deterministic.
MatX3f proceduralAlbedo(const HandModel& hd);

struct SynthOptions {
  // the avatar's +0.01 on the hand pose, so the ground truth is the avatar's geometry
  float poseOffset = 0.01f;
  float scale = 10.f;  // network units per metre
  int centerJoint = 4;
  int aoSamples = 128;
  float aoDistance = 0.03f;  // metres
  float ambient = 0.2f;
  // The key light (cast shadows), fixed in the camera frame by default: keyCamera is its direction
  // (towards the light) in camera axes - x right, y down, z forward - so up and left of the view,
  // 38 degrees off the axis; its shadows depend on the view, as the reference's camera-relative
  // illumination input does (handavatar-reference.md 4.3). keyInCamera false: fixed in the wrist
  // frame instead (it turns with the hand's root), its direction a mix of the rest hand's palm
  // normal, the direction across the palm towards the thumb side (little-finger MCP -> index MCP)
  // and the direction along it (wrist -> middle MCP): from the palm side, over the thumb and the
  // finger tips. keyWeight 0 = the camera light alone (the first synthetic video's shading).
  bool keyInCamera = true;
  Vec3f keyCamera = Vec3f(-0.5f, -0.6f, -1.f);
  float keyPalm = 0.35f, keyThumbward = 0.6f, keyAlong = 0.75f;
  float keyWeight = 0.6f;
  // With the key light: the shading without each group's cast shadows (layers
  // shading_without_<name>.Y), the ground truth of the two shadow edits docs/editing.md measures -
  // the thumb (bones 13-15) and the middle and ring fingers' middle segments (bones 5 and 11).
  std::vector<MeshRenderOptions::UnshadowGroup> unshadowGroups = {{"thumb", {13, 14, 15}},
                                                                  {"middle_ring", {5, 11}}};
};

// The key light's direction in the rest hand's frame (unit; mirrored for a left hand).
Vec3f synthKeyLight(const HandModel& hd, const SynthOptions& o);

// The frame's hand (HD mesh, sealed) in its full camera: layers R,G,B,A (albedo x shading),
// albedo.R/G/B, shading.Y (AO x (ambient + camera light + key light x its visibility)), shadow.Y
// (the key light's cast shadows), shading_lit.Y (the shading without them),
// shading_without_<group>.Y (without one group's cast shadows), Z, N.*, bone.
Image renderSynthFrame(const HandModel& hd, const MatX3f& albedo, const InterHandFrame& f,
                       const SynthOptions& o);

// The reference crop (section 10.2): bilinear resampling of the full image into size x size with
// u_image = (u - size/2) / cropScale + cropCenter.x; outside the image = 0. Values 0..1, `channels`
// per pixel (fewer source channels repeat the last one).
std::vector<float> cropImage(const Image8& im, const InterHandFrame& f, int size, int channels);
// The same crop of a label image (channel 0) by nearest neighbour, labels kept as they are (not
// / 255); outside the image = `outside`.
std::vector<float> cropLabels(const Image8& im, const InterHandFrame& f, int size, float outside);

}  // namespace hvr
