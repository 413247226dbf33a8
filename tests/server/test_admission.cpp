// The server's admission queue (slots, bounded queue, round-robin across clients, timeouts) and the
// echo of client strings into logs and errors; no gRPC traffic.
#include <gtest/gtest.h>

#include <atomic>
#include <limits>
#include <mutex>
#include <thread>
#include <vector>

#include "core/base/error.h"
#include "proto/edit.h"
#include "server/admission.h"

using hvr::server::AdmissionQueue;
using Clock = std::chrono::steady_clock;

namespace {
Clock::time_point far() { return Clock::now() + std::chrono::hours(1); }
void waitFor(const std::function<bool()>& f) {
  for (int i = 0; i < 4000 && !f(); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  ASSERT_TRUE(f());
}
}  // namespace

// One slot, client A queues 4 renders before client B queues 1: B is served second, not fifth.
TEST(Admission, RoundRobinAcrossClients) {
  AdmissionQueue q({1, 16, 30});
  std::unique_ptr<AdmissionQueue::Ticket> held;
  ASSERT_TRUE(q.acquire("A", nullptr, far(), &held).ok());
  EXPECT_EQ(held->queueMs(), 0.0);
  std::mutex mu;
  std::vector<std::string> order;
  std::vector<std::thread> ts;
  auto waiter = [&](std::string c) {
    std::unique_ptr<AdmissionQueue::Ticket> t;
    ASSERT_TRUE(q.acquire(c, nullptr, far(), &t).ok());
    std::lock_guard<std::mutex> lock(mu);
    order.push_back(c);
  };
  for (int i = 0; i < 4; ++i) {
    ts.emplace_back(waiter, "A");
    waitFor([&] { return q.queued() == i + 1; });
  }
  ts.emplace_back(waiter, "B");
  waitFor([&] { return q.queued() == 5; });
  held.reset();  // each waiter releases its slot at once, so grants follow the turn order
  for (auto& t : ts) t.join();
  ASSERT_EQ(order.size(), 5u);
  EXPECT_EQ(order[0], "A");
  EXPECT_EQ(order[1], "B") << "client B waits for one of A's renders, not all four";
  EXPECT_EQ(q.inFlight(), 0);
  EXPECT_EQ(q.queued(), 0);
}

TEST(Admission, FullQueueTimeoutAndCancel) {
  AdmissionQueue q({1, 1, 0.2});
  std::unique_ptr<AdmissionQueue::Ticket> held, t;
  ASSERT_TRUE(q.acquire("A", nullptr, far(), &held).ok());
  // The one queue place is taken by a waiter that then times out after 0.2 s.
  grpc::Status timedOut;
  std::thread w([&] {
    std::unique_ptr<AdmissionQueue::Ticket> x;
    timedOut = q.acquire("B", nullptr, far(), &x);
  });
  waitFor([&] { return q.queued() == 1; });
  grpc::Status full = q.acquire("C", nullptr, far(), &t);
  EXPECT_EQ(full.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_NE(full.error_message().find("max queued renders"), std::string::npos)
      << full.error_message();
  w.join();
  EXPECT_EQ(timedOut.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_NE(timedOut.error_message().find("queue timeout"), std::string::npos)
      << timedOut.error_message();
  EXPECT_EQ(q.queued(), 0);
  // The caller's deadline comes before the queue timeout.
  grpc::Status late = q.acquire("B", nullptr, Clock::now() + std::chrono::milliseconds(20), &t);
  EXPECT_EQ(late.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  // Cancellation is polled while waiting.
  std::atomic<bool> cancel{false};
  grpc::Status cancelled;
  AdmissionQueue q2({1, 4, 30});
  std::unique_ptr<AdmissionQueue::Ticket> h2;
  ASSERT_TRUE(q2.acquire("A", nullptr, far(), &h2).ok());
  std::thread c([&] {
    std::unique_ptr<AdmissionQueue::Ticket> x;
    cancelled = q2.acquire(
        "B", [&] { return cancel.load(); }, far(), &x);
  });
  waitFor([&] { return q2.queued() == 1; });
  cancel = true;
  c.join();
  EXPECT_EQ(cancelled.error_code(), grpc::StatusCode::CANCELLED);
  h2.reset();
  EXPECT_EQ(q2.inFlight(), 0);
}

TEST(Echo, EscapesControlBytesAndTruncates) {
  EXPECT_EQ(hvr::api::echo("synth"), "\"synth\"");
  EXPECT_EQ(hvr::api::echo("a\nb\"c\\d\x1b"), "\"a\\x0ab\\\"c\\\\d\\x1b\"");
  const std::string big(10 << 20, 'x');
  const std::string e = hvr::api::echo(big);
  EXPECT_LT(e.size(), 240u);
  EXPECT_NE(e.find("(10485760 bytes)"), std::string::npos) << e;
}

// The 8-bit view a PNG shows of each layer (api::pngView): analytic values on a 3-pixel frame - a
// near and a far foreground pixel and background.
TEST(PngView, EachLayerMapsAsDocumented) {
  hvr::Image img;
  img.width = 3;
  img.height = 1;
  auto add = [&](const char* name, std::vector<float> v) {
    hvr::Channel c;
    c.name = name;
    c.data = std::move(v);
    img.channels.push_back(std::move(c));
  };
  const float inf = std::numeric_limits<float>::infinity();
  add("R", {0.1f, 0.2f, 0});
  add("G", {0.3f, 0.4f, 0});
  add("B", {0.5f, 0.6f, 0});
  add("A", {1, 0.5f, 0});
  add("Z", {0.4f, 0.6f, inf});
  add("N.X", {-1, 0, 0});
  add("N.Y", {0, 1, 0});
  add("N.Z", {-1, -0.5f, 0});
  add("albedo.R", {0.7f, 0.1f, 0});
  add("albedo.G", {0.6f, 0.2f, 0});
  add("albedo.B", {0.5f, 0.3f, 0});
  add("illum.Y", {0.8f, 1.5f, 0});
  auto at = [](const hvr::Image& v, const char* ch, int i) { return v.find(ch)->data[size_t(i)]; };
  const hvr::Image depth = hvr::api::pngView(img, "depth");
  EXPECT_FLOAT_EQ(at(depth, "R", 0), 1.f);    // nearest foreground: bright
  EXPECT_FLOAT_EQ(at(depth, "G", 1), 0.15f);  // farthest foreground
  EXPECT_FLOAT_EQ(at(depth, "B", 2), 0.f);    // background (+inf)
  EXPECT_FLOAT_EQ(at(depth, "A", 1), 0.5f);   // alpha throughout
  const hvr::Image n = hvr::api::pngView(img, "normal");
  EXPECT_FLOAT_EQ(at(n, "R", 0), 0.f);
  EXPECT_FLOAT_EQ(at(n, "G", 1), 1.f);
  EXPECT_FLOAT_EQ(at(n, "B", 1), 0.25f);
  const hvr::Image il = hvr::api::pngView(img, "illum");
  EXPECT_FLOAT_EQ(at(il, "R", 1), 1.5f);  // (the PNG encoder clamps to 1)
  EXPECT_FLOAT_EQ(at(il, "B", 0), 0.8f);
  const hvr::Image al = hvr::api::pngView(img, "albedo");
  EXPECT_FLOAT_EQ(at(al, "G", 0), 0.6f);
  EXPECT_FLOAT_EQ(at(al, "B", 1), 0.3f);
  EXPECT_FLOAT_EQ(at(hvr::api::pngView(img, "rgba"), "G", 1), 0.4f);
  EXPECT_THROW(hvr::api::pngView(img, "occupancy"), hvr::Error);
}
