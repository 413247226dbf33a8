#include "core/base/json.h"

#include "core/base/error.h"

namespace hvr {

nlohmann::json parseJson(const std::string& text, const std::string& what) {
  try {
    return nlohmann::json::parse(text);
  } catch (const std::exception& e) {
    fail(what, ": not valid JSON: ", e.what());
  }
}

nlohmann::json parseJsonObject(const std::string& text, const std::string& what,
                               const char* expected) {
  nlohmann::json j = parseJson(text, what);
  if (!j.is_object()) fail(what, ": expected ", expected);
  return j;
}

nlohmann::json readJsonFile(const std::string& path, const std::string& what) {
  return parseJson(readTextFile(path, what), path);
}

}  // namespace hvr
