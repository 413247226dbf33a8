// Batch job documents (docs/batch.md): parsed and checked field by field before anything renders,
// so a misspelt, mistyped or out-of-range field is an error naming it, never a silent default hours
// later. No rendering and no network here (the fuzz target fuzz_batch and the unit tests call it
// directly).
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "core/hand/hand_model.h"
#include "core/hand/pose.h"
#include "hvr/v1/hvr.pb.h"

namespace hvr::client {

// Pose objects from a file: a JSON array of them, or one per line (JSON lines).
std::vector<HandPose> readPoses(const std::string& file);

// An edit object (light_scale, albedo_shift, albedo_target, albedo_clamp, shadow_bones; name and
// comment are free text) -> the API's Edit. A field of the wrong type is an error naming it.
void fillEdit(const nlohmann::json& j, hvr::v1::Edit* e, const std::string& where = "edit");

// One pose x camera of a job (an InterHand2.6M frame brings its own camera and ray box).
struct BatchItem {
  Eigen::Matrix<float, 45, 1> pose45 = Eigen::Matrix<float, 45, 1>::Zero();
  Vec3f root = Vec3f::Zero(), transl = Vec3f::Zero(), t = Vec3f::Zero();  // metres
  bool camera = false;
  Mat3f K = Mat3f::Identity(), R = Mat3f::Identity();
  int width = 256, height = 256;
  std::optional<std::pair<Vec3f, Vec3f>> box;  // world metres
  size_t pose = 0, cam = 0;
  Side side = Side::Right;  // the pose's hand
  // what transl places (an InterHand frame's: the network origin)
  TranslOrigin translOrigin = TranslOrigin::Mano;
  // where the pose came from: "poses[3]", "poses.jsonl[3]" or the InterHand image file
  std::string source;
};

struct BatchJob {
  std::string avatar;  // a server's avatar name, or an avatar file (resolved) for local rendering
  std::string avatarGiven;  // as the job gives it (locally also a shipped avatar's name)
  std::vector<std::string> servers;
  std::vector<BatchItem> items;             // poses x cameras, in that order
  std::vector<nlohmann::json> appearances;  // at least one ({} = no edit); each checked
  std::string outDir = "out/batch";         // resolved against the job file's folder
  std::string sampling = "fast", precision = "auto";
  int samples = 0, size = 256;
  // Automatic framing of the frames without a camera: one camera for all of the job's poses (union,
  // the default: the frames line up as a video's), the first pose's, or each frame anew (each).
  std::string framing = "union";
  uint64_t seed = 0;
  double deadline = 600;  // seconds per frame against a server
  // Output: EXR compression or PNG, the layers (empty = all), half floats, a PNG preview beside
  // each EXR.
  std::string encoding = "zip";
  std::vector<std::string> layers;
  bool half = false, pngPreview = false;
  std::string extension() const { return encoding == "png" ? ".png" : ".exr"; }
};

// Parses a job document. `where` names it in errors (the job file's path); files it refers to
// (poses_file, interhand annotations and mano) are resolved against baseDir.
BatchJob parseBatchJob(const std::string& text, const std::string& where,
                       const std::string& baseDir);

// What a job's frames depend on, as one line of text: the avatar, every frame's pose, camera and
// ray box, the appearances and the render and output settings (not the servers, the output folder
// or the deadline). hvr batch keeps it in the output folder (.hvr-batch-job) and refuses to resume
// there with a job whose fingerprint differs, so frames of two jobs are never mixed.
std::string jobFingerprint(const BatchJob& job);

// The same output choices as a server request's (encoding, layers, half).
hvr::v1::Output batchOutput(const BatchJob& job);

}  // namespace hvr::client
