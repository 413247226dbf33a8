#include "core/base/version.h"

#include "hvr_git_version.h"  // generated at build time: HVR_GIT

namespace hvr {

const std::string& versionString() {
  static const std::string v =
      std::string(HVR_VERSION) +
      (std::string(HVR_GIT).empty() ? "" : " (git " + std::string(HVR_GIT) + ")");
  return v;
}

}  // namespace hvr
