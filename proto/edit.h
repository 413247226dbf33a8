// hvr.v1.Edit <-> core::RenderEdit, and its validation: shared by hvr-server and the client's local
// batch path, so both accept exactly the same edits.
#pragma once
#include <string>
#include <string_view>
#include <vector>

#include "core/image/image_io.h"

#include "core/render/neural_render.h"
#include "hvr/v1/hvr.pb.h"

namespace hvr::api {

// "<field> is <v>, allowed <lo> .. <hi>": the wording of every range error of the API.
std::string fmtRange(const char* field, double v, double lo, double hi);
// A client-supplied string as it may appear in a log line or an error message: quoted, with quotes,
// backslashes, control and non-ASCII bytes escaped (\xNN), cut after `maxChars` with the full
// length noted.
std::string echo(std::string_view s, size_t maxChars = 200);
// True when every value of a repeated float field is finite.
bool finiteAll(const google::protobuf::RepeatedField<float>& r);

// Empty when valid, else the error naming the field and the allowed range.
std::string validateEdit(const hvr::v1::Edit& e, const std::string& field);
RenderEdit toRenderEdit(const hvr::v1::Edit& e);

// A rendered frame as a request's Output asks for it: PNG (pngView of its one layer, rgba when
// none) or EXR with the chosen compression, layers (rgba albedo illum depth normal occupancy; none
// = all) and half floats (depth stays float). *channels gets the channel names written. Shared by
// the server and local batch jobs. Empty when `layers` suit a PNG (at most one, and not occupancy),
// else what is wrong with them, e.g. "has 2 layers; a PNG shows one (rgba, albedo, illum, depth or
// normal)". The server and batch jobs check requests with it before rendering.
std::string pngLayersError(const std::vector<std::string>& layers);

// The 8-bit view of one layer that a PNG shows (R, G, B, A): rgba as it is; albedo; illum as grey;
// depth as grey, near bright (1) to far dark (0.15) over the foreground's range; normal as (n + 1)
// / 2; A is the frame's alpha throughout. Throws hvr::Error for another layer.
Image pngView(const Image& src, const std::string& layer);
std::vector<uint8_t> encodeOutput(const Image& img, const hvr::v1::Output& out,
                                  std::vector<std::string>* channels);

}  // namespace hvr::api
