// The neural frame: rays -> intervals (reference ray box or fast bone-box intervals) -> samples ->
// PairOF occupancy (batched) -> directed soft occupancy -> compositing weights -> SELF shading of
// the samples whose weight matters -> front-to-back composite -> EXR layers. Tiles of rays run in
// tbb::parallel_for with per-thread scratch; everything is deterministic for a given request.
#pragma once
#include <functional>
#include <optional>

#include "core/hand/pose.h"
#include "core/image/image_io.h"
#include "core/render/frame_state.h"
#include "kernels/gemm.h"

namespace hvr {

enum class Sampling { Reference, Fast };
// GEMM precision of a request: auto = bf16 (f32 accumulation) in fast mode where the CPU has native
// bf16 (AVX512-BF16 or AMX) and the avatar's calibration did not find that bf16 fails the quality
// gate (ShellMargins::fastBf16), f32 otherwise. Reference sampling always runs f32.
enum class PrecisionRequest { F32, BF16, Auto };
bool parsePrecision(const std::string& s, PrecisionRequest* out);
// What actually runs for (avatar, sampling, request) on this machine.
kern::GemmConfig resolveGemm(const Avatar& a, Sampling sampling, PrecisionRequest req);
// What `--precision auto` runs for an avatar whose calibration found fastBf16 (ShellMargins), in
// words (hvr info, hvr calibrate).
const char* autoPrecisionText(int fastBf16);

struct NeuralCamera {
  Mat3f K = Mat3f::Identity();  // intrinsics of the image (u = column, v = row)
  Mat3f R = Mat3f::Identity();  // world -> camera (network units, dm)
  Vec3f T = Vec3f::Zero();
  int width = 256, height = 256;
};

struct RenderEdit {
  float lightScale = 1.f;            // illumination x s
  std::optional<Vec3f> albedoShift;  // RGB delta added to every sample albedo
  // or: shift so the foreground alpha-weighted mean albedo hits this
  std::optional<Vec3f> albedoTargetMean;
  bool albedoClamp = false;  // clamp edited albedo to [0, 1]
  uint16_t shadowMask = 0;   // bit k: directed occupancy of bone k set to 0
  bool active() const { return lightScale != 1.f || albedoShift || albedoTargetMean || shadowMask; }
};

// One shaded sample, for trainers (hvr prepare): everything SELF needs with the geometry fixed.
struct SampleRecord {
  int32_t pixel;
  float w, t;
  float x[3];      // network frame (dm)
  float D[16];     // directed soft occupancy (after the shadow edit)
  int32_t knn[4];  // 4 nearest posed anchors
  float idw[4];    // their inverse-distance weights (distances clamped to >= 1e-4)
};

struct NeuralRenderParams {
  NeuralCamera cam;
  Vec3f Th = Vec3f::Zero();  // network frame -> world translation (dm): X_world = X_N + Th
  // How the header writes Th back as a pose's transl (metres): Mano, (Th + manoOrigin) / scale
  // (what a smplx-style pose needs to land here); MiddleMcp, Th / scale. The renderer itself only
  // uses Th.
  TranslOrigin translOrigin = TranslOrigin::MiddleMcp;
  // world-frame ray box (after +Th, before the test padding)
  std::optional<std::pair<Vec3f, Vec3f>> rayBox;
  Sampling sampling = Sampling::Reference;
  int fastSamples = 64;  // fast mode: grid samples per ray over the ray box
  // Fast mode stops a ray when transmittance falls below this and gives what is left to the ray's
  // last shaded sample (closing it: alpha -> 1 as the reference's ray through the rest of the
  // surface). 1e-4
  // -> 1e-2: 4-5 % fewer samples, 9-11 % fewer shaded; worst held-out frame of the default
  // avatar 59.07 -> 58.92 dB alpha, demo 48.0 dB, official-case-1 62.96 -> 62.47 dB.
  float fastTermination = 1e-2f;
  bool fastClose = true;  // false: the ray just stops (hvr prepare: its records are the render)
  // Fast mode, coarse-then-refine: every coarseStride-th wanted grid sample until one's alpha
  // exceeds coarseTrigger, then the skipped ones before it and every one after (1 = off). Stride 4
  // missed grazing finger chords of a trained avatar entirely (36 dB alpha on a held-out pose; 3
  // with a 1e-4 trigger too); stride 3 with the 1e-6 trigger held every frame measured (the default
  // avatar's held-out poses 59.0 dB alpha worst, the demo 48.0, official-case-1 62.8, unchanged
  // from stride 2) with 7-13 % fewer samples.
  int coarseStride = 3;
  float coarseTrigger = 1e-6f;
  // ... and a ray whose fastRecoarsen dense samples in a row are at or below the trigger again (it
  // has left the field: past a finger's fringe, or into the gap before the next part) goes back to
  // the coarse phase (0 = off; off with interpolation stride > 1).
  int fastRecoarsen = 2;
  // Fast mode, interpolated dense phase: after the trigger, every fastInterpStride-th grid sample
  // is evaluated; the ones between two evaluated samples are interpolated linearly where alpha
  // changes by at most fastInterpAlpha between them, and evaluated otherwise. 0 = the avatar's
  // calibrated stride (hvr calibrate: the largest that holds its gate; 1 = off, and without
  // calibration); always off for hvr prepare, whose records are the evaluated samples. A smooth,
  // loosely fitted field (official-case-1: alpha rises over ~30 grid samples) gains most; a tight
  // one (the default avatar) hides thin finger chords between two samples and calibrates to 1.
  int fastInterpStride = 0;
  float fastInterpAlpha = 0.05f;
  // Fast mode, image-space interpolation (FrameSetup, interpolateStep): the rays of every 4th pixel
  // in x and y (the lattice) are marched first, then the pixels halfway between them, then the
  // rest. A pixel takes the mean of its 2 (same row or column) or 4 (diagonal) neighbours one step
  // away where they all have alpha > 0; their alpha, premultiplied colour, albedo and illumination
  // differ by at most fastPixelTolerance / step; their depths by at most fastPixelDepth (metres);
  // and the posed proxy seen through the pixel lies where its neighbours' proxy depths put it
  // (within fastPixelDepth), or is missed by all of them - a gap between fingers or a fold narrower
  // than the step shows there, not in the neighbours' colours. Otherwise its own ray is marched. -1
  // = the avatar's calibrated tolerance (hvr calibrate: the largest that holds its gate; without
  // calibration off), 0 = off; always off for hvr prepare, whose records are the marched rays.
  float fastPixelTolerance = -1.f;
  float fastPixelDepth = 0.005f;
  int fastPixelLevels = 2;  // lattice step 2^levels
  // ... and a pixel whose neighbours are all background - outside the shell, or marched to alpha at
  // most fastPixelBackground - is background too (their mean) where the proxy misses it and its
  // chord through the shell is theirs (negative: off). The README demo marched 3,000 such rays of
  // 7,900 (12 % fewer pair evaluations, the same PSNR against reference).
  float fastPixelBackground = 1e-3f;
  // ... and a pixel whose neighbours pass the geometric tests (alpha, proxy, chord) but whose
  // colours differ by more than the tolerance (texture, a shading edge) takes their geometry: their
  // mean alpha and directed occupancy, and the point on its own ray where its proxy hit plus their
  // mean offset of the field's depth from their proxy hits puts the surface - when those offsets
  // agree within fastPixelShadeOffset (metres; 5 mm let a pixel in a fold take its neighbours'
  // alpha, 0.36 off) and the proxy it sees is the same bone as theirs or its parent or child (two
  // touching fingers' proxies may hide a gap in the field: 0.67 off). SELF shades that one point
  // instead of PairOF marching the ray: 12-20 % fewer samples on 128x128 frames of the default
  // avatar, 1.6-4.1 dB rgb against marching those pixels, the frames still 47-51 dB against
  // marching every ray (one point's albedo and illumination against the ray's few shaded samples;
  // test FastSampling.GeometryShadedPixelsStayNearTheirOwnRays).
  bool fastPixelShade = true;
  float fastPixelShadeOffset = 0.002f;
  // Fast mode, bone margin (dm; kern::pairofBatch): a bone takes part in PairOF at a sample only
  // within its tight part box grown by this margin (as well as its padded box), so the pairs of
  // bones whose part is far from the sample are not evaluated. -1 = the avatar's calibrated margin
  // (hvr calibrate: the smallest that costs no frame more than 1 dB; without calibration off), 0 =
  // off; always off for hvr prepare, whose records must reproduce the reference's soft occupancies.
  float fastBoneMargin = -1.f;
  PrecisionRequest precision = PrecisionRequest::Auto;
  // fast mode: bound samples by the calibrated proxy shell when the avatar has one
  bool useShell = true;
  Vec3f background = Vec3f::Zero();  // 0..1
  RenderEdit edit;
  bool perBoneOccupancy = false;  // extra layers occ.b00..b15 (max soft occupancy along the ray)
  float shadeThreshold = 1e-6f;   // reference mode: samples with w <= this are not shaded
  // fast mode: the same (the scale of fastTermination; on official-case-1 30 % fewer shaded
  // samples, rgb vs reference 67.37 -> 67.38 dB)
  float fastShadeThreshold = 1e-4f;
  // Fast mode, shade merging: a sample whose colour weight is below fastShadeMerge is not shaded;
  // its weight goes to the ray's previous shaded sample while the ray's merged weight stays within
  // fastShadeMergeBudget, so a pixel's colour moves by at most the budget times the colour
  // difference between the merged samples (a millimetre or two apart on the ray). 0 = off; off with
  // training records. Official-case-1: 32.7 k -> 18.9 k shaded samples, rgb vs reference 49.83
  // -> 49.82 dB; the README demo 18.1 k -> 13.6 k, 47.65 -> 48.05 dB.
  float fastShadeMerge = 0.03f;
  float fastShadeMergeBudget = 0.1f;
  int tile = 32;
  std::function<bool()> cancelled;  // polled between tiles
  // after each tile, one call at a time (any thread)
  std::function<void(int done, int total)> progress;
  // when set: every shaded sample, in tile, ray, sample order
  std::vector<SampleRecord>* samples = nullptr;
};

struct StageStats {
  double ms = 0;  // CPU milliseconds summed over threads
  int64_t samples = 0;
  double macs = 0;
};

struct NeuralRenderStats {
  StageStats frame, rays, pairof, shading, composite;
  double wallMs = 0;
  // Where the wall time went: setup (validation, the proxy shell, buffers), the first pass (every
  // ray of the coarsest lattice, or every ray), the proxy trace of image-space interpolation, its
  // finer passes (each a barrier across the threads), the film.
  double setupMs = 0, firstPassMs = 0, proxyMs = 0, finerPassesMs = 0, filmMs = 0;
  int64_t validRays = 0, samples = 0, inBox = 0, pairEvals = 0, shaded = 0;
  int64_t interpolatedPixels = 0;  // fast mode's image-space interpolation: valid rays not marched
  // ... and pixels shaded at their neighbours' geometry (not marched)
  int64_t geometryShadedPixels = 0;
  Vec3f albedoMean = Vec3f::Zero();   // foreground alpha-weighted mean albedo before edits
  Vec3f albedoDelta = Vec3f::Zero();  // shift applied
  bool cancelled = false;
  std::string gemm;  // what ran, e.g. "onednn bf16 avx512_core_bf16"
};

struct NeuralFrame {
  Image image;
  NeuralRenderStats stats;
  std::vector<float> rgb, albedo, alpha,
      illum;  // plain buffers (H*W*3 / H*W) for tests and metrics
  std::vector<uint8_t> rayMask;
  // 1 where image-space interpolation filled the pixel, 2 where it was shaded at its neighbours'
  // geometry (fastPixelShade); empty when off.
  std::vector<uint8_t> interpolated;
};

NeuralFrame renderNeural(const Avatar& a, const FrameState& fs, const NeuralRenderParams& p);

// The other hand by exact mirroring (a left hand from a right avatar, or the reverse): x -> -x in
// the world (S) and in the camera (M). mirrorInput flips the pose's axis-angles joint by joint and
// the root, (x, y, z) -> (x, -y, -z): the mirror image of a hand in that pose is the other hand in
// the input pose. mirrorParams maps a camera and hand translation into the mirrored world (R -> M R
// S, T -> M T, Th -> S Th, cx -> W - 1 - cx, the ray box mirrored) and is its own inverse.
// mirrorFrame turns a frame rendered there into the requested one: every layer flipped left-right,
// the normals' x negated, and the header's camera and pose set to the request's (with "side").
FrameInput mirrorInput(const FrameInput& in);
NeuralRenderParams mirrorParams(const NeuralRenderParams& p);
void mirrorFrame(NeuralFrame* fr, const NeuralRenderParams& requested,
                 const FrameInput& requestedInput, Side side, float scale);

// The steps every renderer (hvr render, batch jobs, the server) takes for a hand of either side:
//   const HandSide hs(avatar, input, side);
//   state = buildFrame(avatar, hs.stateInput());            (or the frame cache)
//   autoFrame(state, ...) or hs.intoAvatarWorld(&params);   (a real-world camera)
//   frame = renderNeural(avatar, state, params);  hs.finish(&frame, params);
struct HandSide {
  HandSide(const Avatar& a, const FrameInput& in, Side side)
      : input(in), side(side), scale(a.cfg.scale), mirror(side != a.cfg.side) {}
  FrameInput input;  // as requested (the real world's hand)
  Side side;
  float scale;
  bool mirror;  // the other hand than the avatar's: rendered in the mirrored world, flipped back
  FrameInput stateInput() const { return mirror ? mirrorInput(input) : input; }
  // p->Th as scale x the request's transl in the real world -> the avatar world's Th for state s
  // (built from stateInput()): mirrored for the other hand, then, for smplx's transl
  // (p->translOrigin Mano), moved from the MANO layer's origin to the network origin (Th -=
  // s.manoOrigin, in the avatar world, where s is the state that renders). thIsTransl false: p->Th
  // already places the network origin (a framing's), only mirrored.
  void intoAvatarWorld(NeuralRenderParams* p, const FrameState& s, bool thIsTransl = true) const {
    if (mirror) *p = mirrorParams(*p);
    if (thIsTransl && p->translOrigin == TranslOrigin::Mano) p->Th -= s.manoOrigin;
  }
  // Where the network frame's origin lies in the real world (metres) for a pose's transl: add it to
  // a mesh in network-frame metres (X_N / scale, mirrored back for the other hand).
  Vec3f meshTranslation(const FrameState& s, const Vec3f& transl, TranslOrigin origin) const {
    Vec3f off = origin == TranslOrigin::Mano ? Vec3f(-s.manoOrigin / scale) : Vec3f::Zero();
    if (mirror) off.x() = -off.x();
    return transl + off;
  }
  // p: the parameters the frame was rendered with (the avatar's world).
  void finish(NeuralFrame* fr, const NeuralRenderParams& p) const {
    if (mirror) mirrorFrame(fr, mirrorParams(p), input, side, scale);
  }
};

// Reference ray-box test (rays_intersect_3d_bbox of the reference): d's tiny components replaced by
// +1e-5 in place; valid iff exactly two of the six slab intersections lie in the padded box.
bool referenceRayBox(const Vec3f& boxMin, const Vec3f& boxMax, float pad, const Vec3f& o, Vec3f* d,
                     float* near, float* far);

// Default framing for the network frame: a camera looking along +z at the posed hand, square crop
// 1.3x around its projection (as the reference crops), with Th placing the hand `distance` dm away.
void autoFrame(const FrameState& fs, int size, float distance, NeuralCamera* cam, Vec3f* Th);
// One automatic framing for several poses (a sequence that should not zoom in and out): the square
// camera that holds every pose's posed proxy, each placed as autoFrame places one. mirrored[i]:
// pose i is the other hand than the avatar's, its state built from mirrorInput (its proxy is
// mirrored back, x -> -x, so the camera is the real world's: give it to the frames as a fixed
// camera, mirrorParams does the rest).
void autoFrameUnion(const std::vector<const FrameState*>& states, const std::vector<bool>& mirrored,
                    int size, float distance, NeuralCamera* cam, Vec3f* Th);
// The same, one pose at a time (no state kept: a union over many poses needs one state at a time):
// add() each pose, then frame().
struct FramingBounds {
  float distance;  // dm, as autoFrame's
  float x0 = 1e30f, x1 = -1e30f, y0 = 1e30f,
        y1 = -1e30f;  // the posed proxies' extent on the image plane z = 1
  bool empty = true;
  explicit FramingBounds(float distance) : distance(distance) {}
  void add(const FrameState& fs, bool mirrored);
  void frame(int size, NeuralCamera* cam, Vec3f* Th) const;
};

// Fast sampling's interpolation stride for an avatar with shell margins: renders `poses` blends of
// the pose prior's key poses at 64x64 in reference and fast mode for strides 1..maxStride and
// returns the largest stride (with every smaller one) whose worst frame holds gateDb PSNR in rgb
// and alpha; how says what was measured.
struct InterpCalibration {
  int stride = 1;
  float pixelTolerance = 0;  // image-space interpolation (0 = off)
  float boneMargin = 0;      // dm (NeuralRenderParams::fastBoneMargin; 0 = off)
  int fastBf16 = -1;         // ShellMargins::fastBf16 (-1: the CPU has no native bf16)
  std::string how;
};
// Then, with that stride, the largest image-space pixel tolerance (0.025, 0.05, 0.1, 0.2) whose
// worst frame holds pixelGateDb (0 = none does); then, with both, the smallest bone margin (4,
// 3, 2.5, 2, 1.5 cm) that costs no frame more than 1 dB in rgb or alpha against the same frame
// without one. Last, with all three, whether fast sampling in bf16 (its frame state in bf16 too, as
// frameStateFor builds it) holds bf16GateDb in rgb and alpha on every frame, beside the same in f32
// (only where the CPU has native bf16).
InterpCalibration calibrateInterpolation(
    const Avatar& a, int poses = 6, int maxStride = 4, double gateDb = 50.0,
    const std::function<void(int done, int total)>& progress = {}, double pixelGateDb = 45.0,
    double marginLossDb = 1.0, double bf16GateDb = 40.0);

}  // namespace hvr
