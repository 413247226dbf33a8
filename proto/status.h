// gRPC status codes by name (the spelling of grpc/status.h's enum), for logs, metrics labels, HTTP
// error bodies and CLI messages; "UNKNOWN" outside 0..16.
#pragma once

namespace hvr::api {

const char* statusCodeName(int code);

}  // namespace hvr::api
