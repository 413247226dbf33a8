// The hvr client's remote side: requests to hvr-server (render, sequence, live, appearances) and
// batch jobs (local or against servers), with atomic outputs, a manifest, resume and sharding.
#pragma once
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace hvr {
class Avatar;
namespace api {
struct ResolvedFrame;
}
}  // namespace hvr

namespace hvr::client {

// Transport security for every connection to hvr-server (flags --tls-ca, --tls-cert, --tls-key,
// --token-file, or the environment variables HVR_TLS_CA, HVR_TLS_CERT, HVR_TLS_KEY,
// HVR_TOKEN_FILE).
struct ClientSecurity {
  std::string tlsCa;            // PEM CA bundle: connect with TLS, verifying the server against it
  std::string tlsCert, tlsKey;  // client certificate for mTLS (implies TLS)
  std::string tokenFile;        // bearer token (first line) sent as `authorization: Bearer TOKEN`
};
// Checks the files and keeps them for every later connection; errors name the flag.
void setClientSecurity(const ClientSecurity& s);

struct RemoteRender {
  std::string server, avatar, pose, camera, out, sampling = "fast", appearance, encoding = "zip",
                                                 precision = "auto";
  int size = 256, samples = 0;
  float distance = 0.5f, lightScale = 1.f;
  uint64_t seed = 0;
  std::string albedoShift, albedoTarget, shadowBones;
  bool albedoClamp = false, boneOccupancy = false, half = false;
  std::vector<std::string> layers;
  double deadline = 300;
  double rate = 0;  // hvr live: poses per second read from stdin (0 = as they come)
  // hvr live: progressive frames, the first at 1/preview of the resolution (0 = off)
  int preview = 0;
  std::string framing = "union";  // hvr sequence: automatic framing of all poses at once (union),
                                  // the first's, or each
  bool pngPreviews = false;       // hvr sequence / live: an sRGB PNG beside each EXR received
};

int remoteRender(const RemoteRender& r);
// The request remoteRender would send (pose, camera, options from the flags), resolved for a local
// render exactly as hvr-server resolves it (proto/request.h); errors are the server's messages.
api::ResolvedFrame resolveLocal(const RemoteRender& r, const Avatar& av);
// poses: a JSON array of pose objects, or JSON lines.
int remoteSequence(const RemoteRender& r, const std::string& posesFile, const std::string& outDir);
// Pose JSON lines on stdin -> frames in outDir (frame_<pose id>.exr); prints skipped poses.
int remoteLive(const RemoteRender& r, const std::string& outDir);
// hvr mesh --server: ExportMesh (format from the extension of out: .glb, .ply or .obj), written
// atomically.
struct RemoteMesh {
  std::string server, avatar, pose, out;
  int resolution = 128;
  float level = 0.5f;
  bool noColour = false;
  uint64_t seed = 0;
  double deadline = 300;
};
int remoteMesh(const RemoteMesh& m);
// hvr avatars --server: ListAvatars.
int listRemoteAvatars(const std::string& server);
// The one avatar a server serves (for a command given --server without --avatar); an error naming
// them when it serves several or none.
std::string soleRemoteAvatar(const std::string& server);
int appearanceCommand(const std::string& server, const std::string& verb, const std::string& avatar,
                      const std::string& id, const RemoteRender& edit);

struct BatchOptions {
  std::string job;
  int shard = -1,
      shards = 0;  // from --shard i/n; else JOB_COMPLETION_INDEX / JOB_COMPLETION_COUNT; else 0/1
  bool quiet = false;
  int maxFrames = -1;  // stop after rendering this many (tests: simulate a kill)
};
int runBatch(const BatchOptions& o);

// "a,b,c" -> n finite floats; errors name the flag.
std::vector<float> parseFloatList(const std::string& s, const char* flag, size_t n);
// Comma-separated integers in [lo, hi] (exactly n of them when n > 0); errors name the flag and the
// entry.
std::vector<int> parseIntList(const std::string& s, const char* flag, int lo, int hi, size_t n = 0);

// Edit JSON {"light_scale", "albedo_shift", "albedo_target", "albedo_clamp", "shadow_bones"} -> the
// flags' comma strings (shared by CLI and jobs).
nlohmann::json editJsonFromFlags(const RemoteRender& r);

// Creates the folders above path (nothing when it has none).
void ensureParent(const std::string& path);

}  // namespace hvr::client
