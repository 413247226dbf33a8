// libFuzzer target: batch job documents (client/batch_job), as `hvr batch JOB.json` reads them
// before anything renders. Files a job names (poses_file, interhand) resolve under a folder that
// does not exist, so only the document itself is fuzzed; anything but an hvr::Error escaping is a
// finding.
#include <cstddef>
#include <cstdint>
#include <string>

#include "client/batch_job.h"
#include "core/base/error.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  try {
    const hvr::client::BatchJob job =
        hvr::client::parseBatchJob(text, "fuzz.json", "/nonexistent-hvr-fuzz");
    if (job.items.empty() || job.appearances.empty() || job.avatar.empty())
      __builtin_trap();  // promised non-empty
    for (const auto& it : job.items)
      if (!it.pose45.allFinite() || !it.K.allFinite() || !it.transl.allFinite() || it.width < 1 ||
          it.height < 1)
        __builtin_trap();
    (void)hvr::client::batchOutput(job);
  } catch (const hvr::Error&) {}
  return 0;
}
