// Progress of long CLI work on stderr: on a terminal one line redrawn in place (a bar with rate and
// ETA); otherwise (a log file, a pipe, a Kubernetes Job) plain lines, at most one per 10 % or 10 s,
// so logs never fill with carriage returns.
#pragma once
#include <chrono>
#include <cstddef>
#include <string>

namespace hvr::client {

class Progress {
 public:
  Progress(std::string what, size_t total);
  // done of total finished; `extra` is appended (e.g. "12.3 fps").
  void update(size_t done, const std::string& extra = "");
  // Ends the redrawn line (terminal) or prints the last plain line if not yet printed.
  void finish();
  ~Progress() { finish(); }
  Progress(const Progress&) = delete;
  Progress& operator=(const Progress&) = delete;

 private:
  std::string what_;
  size_t total_, done_ = 0;
  bool tty_, open_ = false, finished_ = false;
  std::chrono::steady_clock::time_point t0_, lastPrint_;
  size_t lastDecile_ = 0;
  void print(bool inPlace, const std::string& extra);
};

}  // namespace hvr::client
