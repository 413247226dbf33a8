// Batch job documents: every field checked by name, type and range before anything renders.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <string>

#include "client/batch_job.h"
#include "core/base/error.h"

using namespace hvr;
using namespace hvr::client;

namespace {

const std::string kPose =
    R"({"hand_pose": [0,0,0.3, 0,0,0.4, 0,0,0.2, 0,0,0.3, 0,0,0.4, 0,0,0.2, 0,0,0.3, 0,0,0.4, 0,0,0.2, 0,0,0.3, 0,0,0.4, 0,0,0.2, 0.3,0,0, 0.2,0,0, 0.1,0,0], "global_orient": [0, 1.57, 0], "transl": [0, 0, 0.5]})";

std::string job(const std::string& extra) {
  return R"({"avatar": "synth", "servers": ["h:1"], "poses": [)" + kPose + "]" + extra + "}";
}

// The error message of parsing `text` (empty when it parses).
std::string errorOf(const std::string& text) {
  try {
    parseBatchJob(text, "job.json", "/jobs");
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

}  // namespace

TEST(BatchJob, ParsesEveryFieldOfTheDocumentedExample) {
  const BatchJob b = parseBatchJob(
      job(R"(, "cameras": [{"fx": 480, "fy": 480, "cx": 128, "cy": 128, "width": 256, "height": 256}, {"fx": 300, "fy": 300, "cx": 64, "cy": 64, "width": 128, "height": 128}],
             "appearances": [{}, {"light_scale": 1.5}, {"shadow_bones": [13, 14, 15]}], "sampling": "reference", "samples": 32, "seed": 7,
             "size": 128, "output_dir": "out/job", "deadline": 60, "precision": "f32", "encoding": "zip", "layers": ["rgba", "depth"],
             "half": true, "png_preview": true, "framing": "first")"),
      "job.json", "/jobs");
  EXPECT_EQ(b.avatar, "synth");   // a server's name, not resolved as a path
  ASSERT_EQ(b.items.size(), 2u);  // 1 pose x 2 cameras
  EXPECT_EQ(b.items[1].cam, 1u);
  EXPECT_EQ(b.items[1].width, 128);
  EXPECT_FLOAT_EQ(b.items[0].pose45[2], 0.3f);
  EXPECT_FLOAT_EQ(b.items[0].transl.z(), 0.5f);
  EXPECT_EQ(b.items[0].source, "poses[0]");
  EXPECT_EQ(b.appearances.size(), 3u);
  EXPECT_EQ(b.sampling, "reference");
  EXPECT_EQ(b.samples, 32);
  EXPECT_EQ(b.seed, 7u);
  EXPECT_EQ(b.size, 128);
  EXPECT_EQ(b.outDir, "/jobs/out/job");
  EXPECT_DOUBLE_EQ(b.deadline, 60);
  EXPECT_EQ(b.encoding, "zip");
  EXPECT_EQ(b.extension(), ".exr");
  EXPECT_EQ(b.layers, (std::vector<std::string>{"rgba", "depth"}));
  EXPECT_TRUE(b.half);
  EXPECT_TRUE(b.pngPreview);
  EXPECT_EQ(b.framing, "first");
  const auto out = batchOutput(b);
  EXPECT_EQ(out.encoding(), hvr::v1::ENCODING_EXR_ZIP);
  EXPECT_EQ(out.layers_size(), 2);
  EXPECT_TRUE(out.half());
  // Defaults; a local job's avatar is a file beside the job.
  const BatchJob d = parseBatchJob(
      R"({"avatar": "a.avatar.safetensors", "poses": [)" + kPose + "]}", "job.json", "/jobs");
  EXPECT_EQ(d.avatar, "/jobs/a.avatar.safetensors");
  EXPECT_EQ(d.sampling, "fast");
  EXPECT_EQ(d.encoding, "zip");  // hvr's default EXR compression (core/image/image_io.h)
  EXPECT_EQ(d.outDir, "/jobs/out/batch");
  EXPECT_EQ(d.appearances.size(), 1u);  // {} = no edit
  EXPECT_EQ(d.framing, "union");        // one camera for the job's poses, as sequences
}

TEST(BatchJob, PosesFileSourcesNameTheFileAndTheIndex) {
  const std::string dir = std::string(HVR_BINARY_DIR) + "/batch_job_test";
  std::filesystem::create_directories(dir);
  {
    std::ofstream f(dir + "/poses.jsonl");
    f << kPose << "\n\n" << kPose << "\n";
  }
  const BatchJob b = parseBatchJob(
      R"({"avatar": "synth", "servers": ["h:1"], "poses_file": "poses.jsonl", "encoding": "png"})",
      "job.json", dir);
  ASSERT_EQ(b.items.size(), 2u);
  EXPECT_EQ(b.items[1].source, "poses.jsonl[1]");
  EXPECT_EQ(b.extension(), ".png");
}

// Each damaged document is an hvr::Error naming the field and what was expected (never an nlohmann
// exception, a default, or a crash).
TEST(BatchJob, DamagedJobsAreErrorsNamingTheField) {
  struct Case {
    std::string text, mustName;
  };
  const Case cases[] = {
      {"{", "not valid JSON"},
      {"[1, 2]", "must be a JSON object"},
      {R"({"poses": []})", "missing field 'avatar'"},
      {R"({"avatar": 5, "poses": []})", "\"avatar\" is 5, expected a string"},
      {job(R"(, "sampeling": "fast")"), "did you mean 'sampling'"},
      {job(R"(, "sampling": "slow")"), "\"sampling\" is \"slow\", expected one of fast, reference"},
      {job(R"(, "sampling": 1)"), "\"sampling\" is 1, expected a string"},
      {job(R"(, "framing": "zoom")"),
       "\"framing\" is \"zoom\", expected one of union, first, each"},
      {job(R"(, "size": "big")"), "\"size\" is \"big\", expected an integer in [8, 8192]"},
      {job(R"(, "size": 1e9)"), "\"size\""},
      {job(R"(, "size": 100000)"), "\"size\" is 100000"},
      {job(R"(, "samples": 1)"), "\"samples\" is 1"},
      {job(R"(, "samples": -3)"), "\"samples\" is -3"},
      {job(R"(, "seed": -1)"), "\"seed\" is -1"},
      {job(R"(, "deadline": 0)"), "\"deadline\" is 0"},
      {job(R"(, "precision": "bf16", "sampling": "reference")"), "needs \"sampling\": \"fast\""},
      {job(R"(, "encoding": "jpeg")"), "\"encoding\" is \"jpeg\""},
      {job(R"(, "encoding": "png", "half": true)"), "\"encoding\": \"png\" writes 8-bit RGBA"},
      {job(R"(, "encoding": "png", "layers": ["rgba", "depth"])"),
       "\"encoding\": \"png\" shows one layer"},
      {job(R"(, "encoding": "png", "layers": ["occupancy"])"),
       "\"encoding\": \"png\" shows one layer"},
      {job(R"(, "layers": ["rgb"])"), "\"layers\" has \"rgb\""},
      {job(R"(, "layers": "rgba")"), "\"layers\" is \"rgba\", expected an array"},
      {job(R"(, "half": 1)"), "\"half\" is 1, expected true or false"},
      {job(R"(, "servers": [1])"), "\"servers\" has 1"},
      {job(R"(, "appearances": [{"light_scale": "bright"}])"),
       "appearances[0]: \"light_scale\" is \"bright\""},
      {job(R"(, "appearances": [{"light_scale": -1}])"),
       "appearances[0].light_scale is -1, allowed 0 .. 100"},
      {job(R"(, "appearances": [{"shadow_bones": [16]}])"), "shadow_bones has 16, allowed 0 .. 15"},
      {job(R"(, "appearances": [{"shadow_bones": [-2]}])"),
       "\"shadow_bones\" has -2, expected bone numbers 0..15"},
      {job(R"(, "appearances": [{"albedo_shift": [0.1, 0]}])"),
       "\"albedo_shift\" is [0.1,0], expected 3 numbers"},
      {job(R"(, "appearances": [{"lightscale": 2}])"), "did you mean 'light_scale'"},
      {job(R"(, "appearances": [7])"), "appearances[0] must be a JSON object"},
      {job(R"(, "cameras": [{"fx": -1}])"), "cameras[0]"},
      {job(R"(, "interhand": {"annotations": "a", "mano": "m"})"),
       "\"interhand\" brings its own poses"},
      {R"({"avatar": "s", "interhand": {"mano": "m"}})", "missing field 'annotations'"},
      {R"({"avatar": "s", "interhand": {"annotations": "a", "split": "dev", "mano": "m"}})",
       "\"split\" is \"dev\""},
      {R"({"avatar": "s", "poses": [{"hand_pose": [1, 2]}]})", "poses[0]"},
      {R"({"avatar": "s", "poses": [{"pca": [0.1, 0.2]}]})",
       "avatars take 45 axis-angles ('hand_pose'), not PCA coefficients"},
      {R"({"avatar": "s", "poses": [7]})", "poses[0]"},
      {R"({"avatar": "s", "poses_file": "missing.jsonl"})", "cannot open poses file"},
      {R"({"avatar": "s"})", "no poses"},
  };
  for (const Case& c : cases) {
    const std::string e = errorOf(c.text);
    EXPECT_NE(e.find(c.mustName), std::string::npos)
        << "job " << c.text << "\n  gave: " << (e.empty() ? "(no error)" : e);
    if (c.mustName != "cannot open poses file") {
      EXPECT_NE(e.find("job.json"), std::string::npos) << e;
    }
  }
}

// The fingerprint hvr batch keeps beside a job's frames: the same for the same frames whatever the
// servers, the output folder, the deadline or the folder the job file was given from; different
// when a pose, a setting or the avatar changes.
TEST(BatchJob, FingerprintFollowsWhatTheFramesDependOn) {
  const std::string local =
      R"({"avatar": "a/default_right.avatar.safetensors", "poses": [)" + kPose + "]}";
  const std::string base = jobFingerprint(parseBatchJob(local, "job.json", "/jobs"));
  EXPECT_EQ(base, jobFingerprint(parseBatchJob(local, "job.json", "/elsewhere/jobs")));
  const std::string remote = jobFingerprint(parseBatchJob(job(""), "job.json", "/jobs"));
  const std::string elsewhere = R"({"avatar": "synth", "servers": ["x:2", "y:3"], "poses": [)" +
                                kPose + R"(], "deadline": 30, "output_dir": "o"})";
  EXPECT_EQ(remote, jobFingerprint(parseBatchJob(elsewhere, "job.json", "/jobs")));
  EXPECT_NE(remote, jobFingerprint(parseBatchJob(job(R"(, "size": 128)"), "job.json", "/jobs")));
  EXPECT_NE(remote, jobFingerprint(
                        parseBatchJob(job(R"(, "sampling": "reference")"), "job.json", "/jobs")));
  EXPECT_NE(remote, jobFingerprint(parseBatchJob(job(R"(, "appearances": [{"light_scale": 2}])"),
                                                 "job.json", "/jobs")));
  std::string moved = job("");
  moved.replace(moved.find("0.5]"), 4, "0.6]");
  EXPECT_NE(remote, jobFingerprint(parseBatchJob(moved, "job.json", "/jobs")));
  std::string other = job("");
  other.replace(other.find("synth"), 5, "other");
  EXPECT_NE(remote, jobFingerprint(parseBatchJob(other, "job.json", "/jobs")));
}
