// hvr.v1.Edit <-> core::RenderEdit, and its validation: shared by hvr-server and the client's local
// batch path, so both accept exactly the same edits.
#pragma once
#include <string>
#include <string_view>

#include "core/neural_render.h"
#include "hvr/v1/hvr.pb.h"

namespace hvr::api {

// "<field> is <v>, allowed <lo> .. <hi>": the wording of every range error of the API.
std::string fmtRange(const char* field, double v, double lo, double hi);
// A client-supplied string as it may appear in a log line or an error message: quoted, with quotes,
// backslashes, control and non-ASCII bytes escaped (\xNN), cut after `maxChars` with the full length noted.
std::string echo(std::string_view s, size_t maxChars = 200);
// True when every value of a repeated float field is finite.
bool finiteAll(const google::protobuf::RepeatedField<float>& r);

// Empty when valid, else the error naming the field and the allowed range.
std::string validateEdit(const hvr::v1::Edit& e, const std::string& field);
RenderEdit toRenderEdit(const hvr::v1::Edit& e);

}  // namespace hvr::api
