// The gRPC client helpers that client/remote.cpp (the commands) and client/batch.cpp (the batch
// runner) share: channel, per-call deadline and credentials, status check, the options of a remote
// render, streamed-frame reassembly, the PNG preview beside an EXR.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "client/remote.h"
#include "core/base/error.h"
#include "hvr/v1/hvr.grpc.pb.h"

namespace hvr::client::detail {

std::unique_ptr<hvr::v1::HandRenderer::Stub> stubFor(const std::string& server);
void setDeadline(grpc::ClientContext* ctx, double s);
void check(const grpc::Status& s, const std::string& what);
hvr::v1::RenderOptions makeOptions(const RemoteRender& r);
void writePngBeside(const std::string& exrPath);

namespace pb = hvr::v1;

struct Received {
  pb::FrameHeader header;
  std::vector<uint8_t> bytes;
};

// Reassembles streamed chunks into frames (by index), checking offsets and the declared sizes.
template <typename Reader>
std::vector<Received> receive(Reader* rd, std::function<void(Received&)> onFrame = nullptr) {
  std::vector<Received> frames;
  std::map<uint32_t, Received> open;
  pb::FrameChunk c;
  while (rd->Read(&c)) {
    Received& f = open[c.index()];
    if (c.has_header()) f.header = c.header();
    if (c.offset() != f.bytes.size())
      fail("server stream: chunk of frame ", c.index(), " at offset ", c.offset(), ", expected ",
           f.bytes.size());
    f.bytes.insert(f.bytes.end(), c.data().begin(), c.data().end());
    if (c.last()) {
      if (f.bytes.size() != f.header.encoded_bytes())
        fail("server stream: frame ", c.index(), " has ", f.bytes.size(),
             " bytes, the header announced ", f.header.encoded_bytes());
      if (onFrame) onFrame(f);
      frames.push_back(std::move(f));
      open.erase(c.index());
    }
  }
  return frames;
}

}  // namespace hvr::client::detail
