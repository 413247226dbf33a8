// Inputs the fuzzers found crashing (tests/fuzz/regressions/<target>/): each must now fail with a
// clear hvr::Error naming the problem, or load; never another exception or a crash.
#include <gtest/gtest.h>

#include <filesystem>

#include "core/base/error.h"
#include "core/formats/npy.h"
#include "core/formats/pickle.h"
#include "core/formats/safetensors.h"
#include "core/image/image_io.h"
#include "tests/fuzz/interhand_input.h"

using namespace hvr;

TEST(FuzzRegressions, EveryFoundInputIsAClearError) {
  const std::filesystem::path root =
      std::filesystem::path(HVR_SOURCE_DIR) / "tests/fuzz/regressions";
  int files = 0;
  for (auto& dir : std::filesystem::directory_iterator(root)) {
    const std::string target = dir.path().filename().string();
    for (auto& f : std::filesystem::directory_iterator(dir.path())) {
      const auto b = readFileBytes(f.path().string());
      ++files;
      try {
        if (target == "npy")
          parseNpy(b.data(), b.size(), f.path().string());
        else if (target == "safetensors")
          parseSafetensors(b.data(), b.size(), f.path().string());
        else if (target == "image")
          readExr(f.path().string());
        else if (target ==
                 "pickle") {  // (a cycle found by the fuzzer leaked on every load: now refused)
          loadPickle(b.data(), b.size(), PickleOptions{}, f.path().string());
          ADD_FAILURE() << f.path() << ": loaded; expected an error";
        } else if (target ==
                   "interhand") {  // (a too-short bbox escaped as std::out_of_range: now named)
          const std::string text(b.begin(), b.end());
          test::interHandFuzzFrames(text);
          ADD_FAILURE() << f.path() << ": loaded; expected an error";
        } else
          ADD_FAILURE() << "no parser for regression folder " << target;
      } catch (const Error& e) {
        EXPECT_GT(std::string(e.what()).size(), 10u) << f.path();
      } catch (const std::exception& e) {
        ADD_FAILURE() << f.path() << ": escaped as " << typeid(e).name() << ": " << e.what();
      }
    }
  }
  EXPECT_GE(files, 1);
}
