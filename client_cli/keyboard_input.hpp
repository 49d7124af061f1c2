#pragma once
// Keys from standard input for `tensorcast drive` and `join`: a raw terminal (every key at
// once), or a pipe or file (scripted: one key at a time, each once the control has caught up,
// that is once the frame of the previous key has come).

#include <deque>
#include <iostream>
#include <string>

#include "drive_control.hpp"
#include "terminal.hpp"

namespace tc::cli {

/// Keys from standard input: a raw terminal (every key at once), or a pipe or file (scripted:
/// one key at a time, each once the frame of the previous one has come).
class KeyboardInput final : public InputDevice {
  public:
    KeyboardInput(int fd, bool scripted) : fd_(fd), scripted_(scripted) {}
    std::string_view name() const override { return scripted_ ? "keys from stdin" : "keyboard"; }
    void poll(DriveControl& control) override {
        if (!eof_) {
            bool eof = false;
            auto bytes = read_available(fd_, 0, eof);
            if (!bytes) {
                eof = true;
                std::cerr << "tensorcast: reading the keys: " << bytes.error() << "\n";
            }
            eof_ = eof;
            if (bytes) {
                for (Action a : decoder_.feed(*bytes))
                    queue_.push_back(a);
            }
        }
        while (!queue_.empty() && (!scripted_ || control.caught_up())) {
            const Action a = queue_.front();
            queue_.pop_front();
            control.apply(a);
            if (scripted_)
                break;
        }
    }
    /// At end of input with every key used.
    bool ended() const { return eof_ && queue_.empty(); }
    bool scripted() const { return scripted_; }

  private:
    int fd_;
    bool scripted_;
    bool eof_ = false;
    KeyDecoder decoder_;
    std::deque<Action> queue_;
};

}  // namespace tc::cli
