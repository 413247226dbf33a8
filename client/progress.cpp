#include "client/progress.h"

#include <unistd.h>

#include <algorithm>
#include <cstdio>

namespace hvr::client {

Progress::Progress(std::string what, size_t total)
    : what_(std::move(what)),
      total_(total),
      tty_(isatty(STDERR_FILENO) == 1),
      t0_(std::chrono::steady_clock::now()),
      lastPrint_(t0_) {}

void Progress::print(bool inPlace, const std::string& extra) {
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
  const double eta = done_ ? s / double(done_) * double(total_ - std::min(done_, total_)) : 0.0;
  std::string bar;
  if (inPlace) {
    const size_t w = 30, fill = total_ ? w * std::min(done_, total_) / total_ : w;
    bar.reserve(w + 3);
    bar.push_back('[');
    bar.append(fill, '#');
    bar.append(w - fill, '.');
    bar.append("] ");
  }
  std::fprintf(stderr, "%s%s: %s%zu/%zu, %.0f s elapsed, ETA %.0f s%s%s%s", inPlace ? "\r" : "",
               what_.c_str(), bar.c_str(), done_, total_, s, eta, extra.empty() ? "" : ", ",
               extra.c_str(), inPlace ? "   " : "\n");
  std::fflush(stderr);
}

void Progress::update(size_t done, const std::string& extra) {
  done_ = done;
  if (tty_) {
    print(true, extra);
    open_ = true;
    return;
  }
  const auto now = std::chrono::steady_clock::now();
  const size_t decile = total_ ? 10 * std::min(done_, total_) / total_ : 10;
  if (decile > lastDecile_ || now - lastPrint_ >= std::chrono::seconds(10) || done_ == total_) {
    lastDecile_ = decile;
    lastPrint_ = now;
    print(false, extra);
    if (done_ == total_) finished_ = true;
  }
}

void Progress::finish() {
  if (finished_) return;
  finished_ = true;
  if (tty_) {
    if (open_) std::fprintf(stderr, "\n");
  } else if (done_ != total_ && done_ > 0) {
    print(false, "");
  }
}

}  // namespace hvr::client
