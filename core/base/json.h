// JSON input as hvr reads it: one prologue (parse, name the input when it is not JSON or not an
// object) for the pose, camera, batch-job and settings files and messages.
#pragma once
#include <string>

#include <nlohmann/json.hpp>

namespace hvr {

// `text` parsed; fails "<what>: not valid JSON: <parser's message>".
nlohmann::json parseJson(const std::string& text, const std::string& what);
// The same, and fails "<what>: expected <expected>" unless it is an object.
nlohmann::json parseJsonObject(const std::string& text, const std::string& what,
                               const char* expected = "a JSON object");
// The file at `path` read whole (fails "cannot open <what> '<path>'"), then parseJson with `path`
// as what.
nlohmann::json readJsonFile(const std::string& path, const std::string& what);

}  // namespace hvr
