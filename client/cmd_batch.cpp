// hvr batch: a job (poses x cameras x appearances) locally or on servers; resumable, shardable
// (docs/batch.md).
#include <string>

#include "client/commands.h"
#include "core/base/error.h"

namespace hvr::client {
namespace {

class BatchCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand(
        "batch",
        "render a job (poses x cameras x appearances) locally or on servers; resumable, shardable");
    cmd_->add_option("job", bo_.job, "JOB.json (docs/batch.md)")
        ->required()
        ->check(CLI::ExistingFile);
    cmd_->add_option(
        "--shard", shard_,
        "i/n: render frames with index % n == i (default JOB_COMPLETION_INDEX/COUNT, else 0/1)");
    cmd_->add_flag("--quiet", bo_.quiet, "no progress bar");
    cmd_->add_option("--max-frames", bo_.maxFrames,
                     "stop after N frames (a job cut short resumes on the next run)");
  }
  std::vector<CLI::App*> remote() const override { return {cmd_}; }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    if (!shard_.empty()) {
      auto slash = shard_.find('/');
      try {
        if (slash == std::string::npos) throw 1;
        bo_.shard = std::stoi(shard_.substr(0, slash));
        bo_.shards = std::stoi(shard_.substr(slash + 1));
      } catch (...) {
        hvr::fail("--shard is '", shard_, "', expected i/n");
      }
    }
    return runBatch(bo_);
  }

 private:
  CLI::App* cmd_ = nullptr;
  BatchOptions bo_;
  std::string shard_;
};

}  // namespace

std::unique_ptr<Command> makeBatchCommand() { return std::make_unique<BatchCommand>(); }

}  // namespace hvr::client
