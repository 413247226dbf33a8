// Where hvr's shipped assets (the default avatar, hands and poses) are: $HVR_ASSETS_DIR when set,
// else the source tree this binary was built from, else the installed copy (/usr/share/hvr/assets,
// the container's).
#pragma once
#include <string>

namespace hvr {

// The assets folder found (the source tree's path when none exists, so errors name a real
// candidate).
std::string assetsDir();
// assetsDir() + "/" + rel, e.g. defaultAsset("avatars/default_right.avatar.safetensors").
std::string defaultAsset(const std::string& rel);

inline const char* kDefaultAvatarRel = "avatars/default_right.avatar.safetensors";
inline const char* kDefaultHandRel = "hands/webxr_right.hand.safetensors";
inline const char* kDefaultLeftHandRel =
    "hands/webxr_left.hand.safetensors";  // the mesh preview of "side": "left" poses
inline const char* kDefaultPoseRel = "poses/demo.pose.json";

}  // namespace hvr
