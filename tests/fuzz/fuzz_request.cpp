// libFuzzer target, structure-aware: serialized hvr.v1.RenderRequest messages through the server's
// request validation (the path every Render takes before rendering), and hvr.v1.ExportMeshRequest
// messages through ExportMesh's (the first byte picks which: even = render, odd = mesh export). A
// custom mutator edits the parsed message through protobuf reflection (fields set, cleared,
// repeated values added or removed, enum values out of range, floats NaN / inf / huge, long and
// hostile strings), so inputs stay well-formed protobuf.
#include <google/protobuf/descriptor.h>
#include <google/protobuf/message.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <random>

#include "server/service.h"

namespace pb = hvr::v1;
using google::protobuf::FieldDescriptor;
using google::protobuf::Message;
using google::protobuf::Reflection;

namespace {
hvr::server::HandRendererService& service() {
  static auto reg = [] {
    auto r = std::make_shared<hvr::server::AvatarRegistry>();
    auto a = std::make_shared<hvr::Avatar>();
    a->cfg.name = "synth";
    a->cfg.scale = 10.f;
    r->add("synth", a);  // validation needs only the avatar's configuration
    return r;
  }();
  static hvr::server::HandRendererService s(hvr::server::ServerOptions{}, reg);
  return s;
}

float interestingFloat(std::mt19937& g) {
  const float v[] = {0.f,
                     1.f,
                     -1.f,
                     0.5f,
                     100.f,
                     101.f,
                     1e3f,
                     1001.f,
                     2e18f,
                     3e38f,
                     -3e38f,
                     1e-40f,
                     std::numeric_limits<float>::infinity(),
                     -std::numeric_limits<float>::infinity(),
                     std::nanf("")};
  if (g() % 3 == 0) return std::uniform_real_distribution<float>(-10.f, 10.f)(g);
  return v[g() % (sizeof v / sizeof v[0])];
}
uint64_t interestingInt(std::mt19937& g) {
  const uint64_t v[] = {0,           1,           2,           3,           4,     5,
                        7,           8,           9,           15,          16,    17,
                        45,          64,          99,          256,         1023,  1024,
                        1025,        2048,        2049,        8192,        65535, (3u << 20) + 1,
                        0x7fffffffu, 0x80000000u, 0xffffffffu, ~uint64_t(0)};
  return v[g() % (sizeof v / sizeof v[0])];
}
std::string interestingString(std::mt19937& g) {
  switch (g() % 6) {
    case 0: return "synth";
    case 1: return "";
    case 2: return "rgba";
    case 3: return std::string(g() % 5000, 'x');
    case 4: return "evil\nline\x1b[31m\"'\\";
    default: {
      std::string s(g() % 40, ' ');
      for (char& c : s) c = char(g());
      return s;
    }
  }
}

void mutate(Message* m, std::mt19937& g, int depth) {
  const auto* d = m->GetDescriptor();
  const Reflection* r = m->GetReflection();
  if (d->field_count() == 0) return;
  const FieldDescriptor* f = d->field(int(g() % unsigned(d->field_count())));
  if (g() % 8 == 0) {
    r->ClearField(m, f);
    return;
  }
  if (f->is_repeated()) {
    const int n = r->FieldSize(*m, f);
    const unsigned op = g() % 4;
    if (op == 0 && n > 0) {
      r->RemoveLast(m, f);
      return;
    }
    if (op == 1 && n < 64) {  // grow to a count near a limit
      const int want = int(interestingInt(g) % 60);
      for (int i = n; i < want; ++i) {
        switch (f->cpp_type()) {
          case FieldDescriptor::CPPTYPE_FLOAT: r->AddFloat(m, f, interestingFloat(g)); break;
          case FieldDescriptor::CPPTYPE_UINT32:
            r->AddUInt32(m, f, uint32_t(interestingInt(g)));
            break;
          case FieldDescriptor::CPPTYPE_STRING: r->AddString(m, f, interestingString(g)); break;
          default: return;
        }
      }
      return;
    }
    switch (f->cpp_type()) {
      case FieldDescriptor::CPPTYPE_FLOAT:
        if (n > 0 && op == 2)
          r->SetRepeatedFloat(m, f, int(g() % unsigned(n)), interestingFloat(g));
        else
          r->AddFloat(m, f, interestingFloat(g));
        break;
      case FieldDescriptor::CPPTYPE_UINT32: r->AddUInt32(m, f, uint32_t(interestingInt(g))); break;
      case FieldDescriptor::CPPTYPE_STRING: r->AddString(m, f, interestingString(g)); break;
      case FieldDescriptor::CPPTYPE_MESSAGE:
        if (depth < 6)
          mutate(n > 0 && op == 2 ? r->MutableRepeatedMessage(m, f, int(g() % unsigned(n)))
                                  : r->AddMessage(m, f),
                 g, depth + 1);
        break;
      default: break;
    }
    return;
  }
  switch (f->cpp_type()) {
    case FieldDescriptor::CPPTYPE_MESSAGE:
      if (depth < 6) mutate(r->MutableMessage(m, f), g, depth + 1);
      break;
    case FieldDescriptor::CPPTYPE_FLOAT: r->SetFloat(m, f, interestingFloat(g)); break;
    case FieldDescriptor::CPPTYPE_DOUBLE: r->SetDouble(m, f, double(interestingFloat(g))); break;
    case FieldDescriptor::CPPTYPE_UINT32: r->SetUInt32(m, f, uint32_t(interestingInt(g))); break;
    case FieldDescriptor::CPPTYPE_UINT64: r->SetUInt64(m, f, interestingInt(g)); break;
    case FieldDescriptor::CPPTYPE_INT32: r->SetInt32(m, f, int32_t(interestingInt(g))); break;
    case FieldDescriptor::CPPTYPE_INT64: r->SetInt64(m, f, int64_t(interestingInt(g))); break;
    case FieldDescriptor::CPPTYPE_BOOL: r->SetBool(m, f, !r->GetBool(*m, f)); break;
    case FieldDescriptor::CPPTYPE_ENUM:
      r->SetEnumValue(m, f, int(interestingInt(g) % 128) - 8);
      break;  // out-of-range values too
    case FieldDescriptor::CPPTYPE_STRING: r->SetString(m, f, interestingString(g)); break;
  }
}
}  // namespace

// One message of the input (after its kind byte) parsed, nudged towards the interesting paths (the
// fuzzer's avatar, a full hand pose now and then), mutated and serialized.
template <class Request>
std::string mutatedRequest(const uint8_t* data, size_t size, std::mt19937& g,
                           pb::Pose* (*pose)(Request&)) {
  Request q;
  if (size < 1 || !q.ParseFromArray(data + 1, int(size - 1))) q.Clear();
  if (q.avatar().empty() && g() % 4 != 0) q.set_avatar("synth");
  if (pose(q)->hand_pose_size() == 0 && g() % 2)
    for (int i = 0; i < 45; ++i) pose(q)->add_hand_pose(0.1f);
  for (unsigned k = 1 + g() % 3; k > 0; --k) mutate(&q, g, 0);
  return q.SerializeAsString();
}

extern "C" size_t LLVMFuzzerCustomMutator(uint8_t* data, size_t size, size_t maxSize,
                                          unsigned int seed) {
  std::mt19937 g(seed);
  if (maxSize < 2) return size;
  uint8_t kind = size > 0 ? data[0] : uint8_t(g());
  if (g() % 16 == 0) kind = uint8_t(kind + 1);  // now and then the other message
  const std::string out =
      kind % 2 == 0 ? mutatedRequest<pb::RenderRequest>(
                          data, size, g,
                          [](pb::RenderRequest& q) { return q.mutable_frame()->mutable_pose(); })
                    : mutatedRequest<pb::ExportMeshRequest>(
                          data, size, g, [](pb::ExportMeshRequest& q) { return q.mutable_pose(); });
  if (out.size() + 1 > maxSize) return size;
  data[0] = kind;
  std::memcpy(data + 1, out.data(), out.size());
  return out.size() + 1;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  hvr::server::ResolvedFrame rf;
  grpc::Status s;
  const bool render = data[0] % 2 == 0;
  if (render) {
    pb::RenderRequest q;
    if (!q.ParseFromArray(data + 1, int(size - 1))) return 0;
    s = service().validate(q, &rf);
  } else {
    pb::ExportMeshRequest q;
    if (!q.ParseFromArray(data + 1, int(size - 1))) return 0;
    hvr::MeshExportOptions opt;
    s = service().validateMesh(q, hvr::server::Tenant{}, &rf, &opt);
    if (s.ok() &&
        (opt.resolution < 8 || opt.resolution > 256 || !(opt.level > 0.f && opt.level < 1.f)))
      __builtin_trap();
    if (s.ok() && (!rf.input.pose45.allFinite() || !rf.input.root.allFinite())) __builtin_trap();
  }
  if (s.ok() && render) {
    // What validation lets through must be a render the core accepts: finite, within the limits.
    const auto& p = rf.params;
    if (!p.cam.K.allFinite() || !p.cam.R.allFinite() || !p.cam.T.allFinite() || !p.Th.allFinite())
      __builtin_trap();
    if (!rf.autoFrame &&
        (p.cam.width < 1 || p.cam.height < 1 || p.cam.width > 2048 || p.cam.height > 2048))
      __builtin_trap();
    if (rf.autoFrame &&
        (rf.size < 8 || rf.size > 2048 || !(rf.distance >= 0.05f && rf.distance <= 100.f)))
      __builtin_trap();
  } else if (!s.ok() && s.error_message().size() > 2000) {
    __builtin_trap();  // echoed input must be cut
  }
  return 0;
}
