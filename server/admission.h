// Admission control for hvr-server: a fixed number of render slots, a bounded wait queue served
// round-robin across clients (so one client with many requests cannot crowd out another), and a
// watchdog that cancels calls whose deadline (idle or whole-call) has passed.
//
// A slot is taken per frame being rendered, never per stream: an idle RenderLive stream or the gap
// between two frames of a RenderSequence holds nothing.
#pragma once
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <condition_variable>
#include <deque>
#include <functional>
#include <list>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

namespace hvr::server {

class AdmissionQueue {
 public:
  using Clock = std::chrono::steady_clock;
  struct Options {
    int slots = 2;              // renders in flight
    int maxQueued = 64;         // waiting renders; more are RESOURCE_EXHAUSTED at once
    double queueTimeoutS = 30;  // longest wait for a slot
  };
  // Holds one slot; releasing it (destruction) hands the slot to the next client in turn.
  class Ticket {
   public:
    ~Ticket();
    double queueMs() const { return queueMs_; }
    Ticket(const Ticket&) = delete;
    Ticket& operator=(const Ticket&) = delete;

   private:
    friend class AdmissionQueue;
    Ticket(AdmissionQueue* q, double ms) : q_(q), queueMs_(ms) {}
    AdmissionQueue* q_;
    double queueMs_;
  };

  explicit AdmissionQueue(Options o) : opt_(o) {}
  // Waits for a slot, served round-robin over `client` keys. OK with *t set; RESOURCE_EXHAUSTED
  // when the queue is full or the wait exceeds the queue timeout; DEADLINE_EXCEEDED when `deadline`
  // comes first; CANCELLED when `cancelled()` turns true (polled). A draining server refuses new
  // calls before they get here; frames of calls already running (queued ones too) are still served
  // within the grace period.
  grpc::Status acquire(const std::string& client, const std::function<bool()>& cancelled,
                       Clock::time_point deadline, std::unique_ptr<Ticket>* t);
  int inFlight() const;
  int queued() const;
  const Options& options() const { return opt_; }

 private:
  struct Waiter {
    std::string client;
    bool granted = false;
  };
  void release();
  void dispatchLocked();

  const Options opt_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  int busy_ = 0, queued_ = 0;
  std::map<std::string, std::deque<Waiter*>> waiting_;  // per client, in arrival order
  std::list<std::string> turn_;  // clients with waiters; the front is served next
};

// Cancels registered calls whose deadline has passed (one thread for the whole server). Used for
// the first-message and idle timeouts of streams and for their whole-call deadline.
class Watchdog {
 public:
  using Clock = std::chrono::steady_clock;
  Watchdog();
  ~Watchdog();
  class Watch {
   public:
    ~Watch();
    void extend(Clock::time_point idleDeadline);  // a new message came: the idle deadline moves
    bool fired() const;                           // the watchdog cancelled the call
    std::string reason() const;                   // "idle" or "call"
    Watch(const Watch&) = delete;
    Watch& operator=(const Watch&) = delete;

   private:
    friend class Watchdog;
    Watch(Watchdog* w, grpc::ServerContext* ctx, Clock::time_point idle, Clock::time_point call)
        : w_(w), ctx_(ctx), idle_(idle), call_(call) {}
    Watchdog* w_;
    grpc::ServerContext* ctx_;
    Clock::time_point idle_, call_;
    bool fired_ = false;
    std::string reason_;
  };
  // Watches `ctx` until the returned Watch is destroyed: TryCancel at min(idle, call).
  std::unique_ptr<Watch> watch(grpc::ServerContext* ctx, Clock::time_point idle,
                               Clock::time_point call);

 private:
  void run();
  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::list<Watch*> watches_;
  bool stop_ = false;
  std::thread thread_;
};

}  // namespace hvr::server
