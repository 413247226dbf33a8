#include "server/admission.h"

#include <algorithm>

namespace hvr::server {

using grpc::Status;
using grpc::StatusCode;

AdmissionQueue::Ticket::~Ticket() { q_->release(); }

void AdmissionQueue::release() {
  std::lock_guard<std::mutex> lock(mu_);
  --busy_;
  dispatchLocked();
}

// Hands free slots to waiters: the client at the front of the turn list gets its oldest waiter
// served, then goes to the back if it has more.
void AdmissionQueue::dispatchLocked() {
  bool any = false;
  while (busy_ < opt_.slots && !turn_.empty()) {
    const std::string c = turn_.front();
    turn_.pop_front();
    auto it = waiting_.find(c);
    Waiter* w = it->second.front();
    it->second.pop_front();
    if (it->second.empty())
      waiting_.erase(it);
    else
      turn_.push_back(c);
    w->granted = true;
    ++busy_;
    --queued_;
    any = true;
  }
  if (any) cv_.notify_all();
}

Status AdmissionQueue::acquire(const std::string& client, const std::function<bool()>& cancelled,
                               Clock::time_point deadline, std::unique_ptr<Ticket>* t) {
  const auto t0 = Clock::now();
  const auto queueEnd = t0 + std::chrono::milliseconds(int64_t(opt_.queueTimeoutS * 1000));
  std::unique_lock<std::mutex> lock(mu_);
  if (busy_ < opt_.slots && turn_.empty()) {
    ++busy_;
    t->reset(new Ticket(this, 0.0));
    return Status::OK;
  }
  if (queued_ >= opt_.maxQueued)
    return Status(StatusCode::RESOURCE_EXHAUSTED,
                  "server busy: " + std::to_string(opt_.slots) + " renders in flight and " +
                      std::to_string(queued_) + " waiting (max queued renders); retry later");
  Waiter w{client};
  auto& dq = waiting_[client];
  if (dq.empty()) turn_.push_back(client);
  dq.push_back(&w);
  ++queued_;
  Status why;
  while (!w.granted) {
    const auto now = Clock::now();
    if (now >= deadline)
      why =
          Status(StatusCode::DEADLINE_EXCEEDED, "deadline passed while waiting for a render slot");
    else if (now >= queueEnd)
      why = Status(StatusCode::RESOURCE_EXHAUSTED,
                   "server busy: no render slot within the queue timeout of " +
                       std::to_string(int(opt_.queueTimeoutS)) + " s (max concurrent renders " +
                       std::to_string(opt_.slots) + "); retry later");
    else if (cancelled && cancelled())
      why =
          Status(StatusCode::CANCELLED, "cancelled by the client while waiting for a render slot");
    if (!why.ok()) break;
    // Wakes on a grant, or every 50 ms to poll cancellation.
    cv_.wait_until(lock, std::min({deadline, queueEnd, now + std::chrono::milliseconds(50)}));
  }
  if (!w.granted) {  // leave the queue
    auto it = waiting_.find(client);
    it->second.erase(std::find(it->second.begin(), it->second.end(), &w));
    if (it->second.empty()) {
      waiting_.erase(it);
      turn_.remove(client);
    }
    --queued_;
    return why;
  }
  t->reset(new Ticket(this, std::chrono::duration<double, std::milli>(Clock::now() - t0).count()));
  return Status::OK;
}

int AdmissionQueue::inFlight() const {
  std::lock_guard<std::mutex> lock(mu_);
  return busy_;
}

int AdmissionQueue::queued() const {
  std::lock_guard<std::mutex> lock(mu_);
  return queued_;
}

// ---------------------------------------------------------------------------------------------
Watchdog::Watchdog() : thread_([this] { run(); }) {}

Watchdog::~Watchdog() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  thread_.join();
}

std::unique_ptr<Watchdog::Watch> Watchdog::watch(grpc::ServerContext* ctx, Clock::time_point idle,
                                                 Clock::time_point call) {
  std::unique_ptr<Watch> w(new Watch(this, ctx, idle, call));
  {
    std::lock_guard<std::mutex> lock(mu_);
    watches_.push_back(w.get());
  }
  cv_.notify_all();
  return w;
}

Watchdog::Watch::~Watch() {
  std::lock_guard<std::mutex> lock(w_->mu_);
  w_->watches_.remove(this);
}

void Watchdog::Watch::extend(Clock::time_point idle) {
  std::lock_guard<std::mutex> lock(w_->mu_);
  idle_ = idle;
}

bool Watchdog::Watch::fired() const {
  std::lock_guard<std::mutex> lock(w_->mu_);
  return fired_;
}

std::string Watchdog::Watch::reason() const {
  std::lock_guard<std::mutex> lock(w_->mu_);
  return reason_;
}

void Watchdog::run() {
  std::unique_lock<std::mutex> lock(mu_);
  while (!stop_) {
    const auto now = Clock::now();
    auto next = now + std::chrono::seconds(1);
    for (Watch* w : watches_) {
      if (w->fired_) continue;
      if (now >= w->idle_ || now >= w->call_) {
        w->fired_ = true;
        w->reason_ = now >= w->call_ ? "call" : "idle";
        w->ctx_->TryCancel();  // thread-safe; the handler's blocked Read/Write return false
        continue;
      }
      next = std::min({next, w->idle_, w->call_});
    }
    cv_.wait_until(lock, next);
  }
}

}  // namespace hvr::server
