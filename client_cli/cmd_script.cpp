// tensorcast script: runs a file of protocol steps against a server; exits 1 at the first
// failed expectation, with what was expected and what came.

#include <fmt/format.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <thread>

#include "cli_common.hpp"
#include "codec/encoder.hpp"
#include "commands.hpp"
#include "frame_output.hpp"
#include "script.hpp"

namespace tc::cli {

namespace po = boost::program_options;
namespace fs = std::filesystem;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

constexpr std::string_view kCmd = "script";

struct Frame {
    protocol::FrameHeader header;
    std::vector<std::uint8_t> message;  // header + payload
    std::span<const std::uint8_t> payload() const {
        return std::span(message).subspan(message.size() - header.payload_size);
    }
};

struct StepFailure {
    int code = kExitFailed;
    std::vector<std::string> lines;
};

class Runner {
  public:
    Runner(Connection& conn, std::vector<Step> steps, fs::path script_dir, fs::path out_dir,
           bool write_references)
        : conn_(conn),
          steps_(std::move(steps)),
          script_dir_(std::move(script_dir)),
          out_dir_(std::move(out_dir)),
          write_references_(write_references) {}

    int run() {
        const auto start = Clock::now();
        for (std::size_t i = 0; i < steps_.size(); ++i) {
            index_ = i;
            const Step& step = steps_[i];
            const auto t0 = Clock::now();
            if (step.kind != StepKind::expect) {
                last_error_ = nullptr;
                notes_.clear();
            }
            auto result = execute(step);
            const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
            const std::string head =
                fmt::format("[{:2d}] line {:<3d} {}", i + 1, step.line, step.summary());
            if (!result) {
                std::cout << head << ": FAILED (" << fmt::format("{:.1f} ms", ms) << ")\n";
                for (const auto& l : result.error().lines)
                    std::cout << "       " << l << "\n";
                std::cout << "       the step: " << step.source << "\n";
                std::cout << fmt::format(
                    "tensorcast script: FAILED at step {} (line {}); {} of {} steps passed\n",
                    i + 1, step.line, i, steps_.size());
                std::cout.flush();
                return result.error().code;
            }
            if (step.kind != StepKind::expect)
                last_step_ms_ = ms;
            std::cout << head << ": ok (" << fmt::format("{:.1f} ms", ms) << ")";
            if (!result->empty())
                std::cout << ": " << *result;
            std::cout << "\n";
        }
        // Errors for the last messages would otherwise go unseen.
        if (auto ok = barrier(); !ok) {
            std::cout << "[end] after the last step: FAILED\n";
            for (const auto& l : ok.error().lines)
                std::cout << "       " << l << "\n";
            return ok.error().code;
        }
        const double s = std::chrono::duration<double>(Clock::now() - start).count();
        std::cout << fmt::format("tensorcast script: passed, {} steps in {:.1f} s\n", steps_.size(),
                                 s);
        return kExitOk;
    }

  private:
    using Result = std::expected<std::string, StepFailure>;

    std::chrono::milliseconds timeout(const Step& s) const {
        if (s.spec.contains("timeout_s"))
            return std::chrono::milliseconds(
                static_cast<long>(s.spec["timeout_s"].get<double>() * 1000.0));
        return conn_.timeout();
    }

    /// Whether the next step expects an error (then this step's error is no failure).
    bool next_expects_error() const {
        if (index_ + 1 >= steps_.size())
            return false;
        const Step& n = steps_[index_ + 1];
        return n.kind == StepKind::expect && n.spec.contains("error") && !n.spec["error"].is_null();
    }

    static StepFailure fail(int code, std::string line) { return {code, {std::move(line)}}; }

    Result error_result(const json& error, std::string what) {
        if (next_expects_error())
            return what + ": error " + describe_error(error) + " (the next step expects one)";
        auto f = server_failure(error);
        return std::unexpected(fail(f.code, f.message));
    }

    /// Reads the next message; handles frames (acknowledging stream frames) and errors.
    /// Returns false on timeout (the connection then is closed).
    std::expected<client::Message, StepFailure> next(Clock::time_point deadline,
                                                     bool allow_timeout = false) {
        for (;;) {
            const auto now = Clock::now();
            const auto wait =
                deadline > now
                    ? std::chrono::duration_cast<std::chrono::milliseconds>(deadline - now)
                    : std::chrono::milliseconds(0);
            auto m = conn_.ws().poll(wait);
            if (!m)
                return std::unexpected(fail(kExitProtocol, m.error()));
            if (!*m) {
                if (allow_timeout)
                    return client::Message{};
                return std::unexpected(fail(kExitProtocol,
                                            "timed out waiting for the server (raise --timeout or "
                                            "the step's \"timeout_s\")"));
            }
            client::Message msg = std::move(**m);
            if (msg.binary) {
                auto f = decode(msg);
                if (!f)
                    return std::unexpected(fail(f.error().code, f.error().message));
                last_frame_ = Frame{f->header, std::move(msg.data)};
                decoded_.reset();
                if (last_frame_->header.streamed) {
                    if (auto ok = conn_.send(protocol::Ack{last_frame_->header.frame_number}); !ok)
                        return std::unexpected(fail(ok.error().code, ok.error().message));
                }
                client::Message marker;
                marker.binary = true;
                return marker;  // the frame is in last_frame_
            }
            auto decoded = decode_control(msg);
            if (!decoded)
                return std::unexpected(fail(decoded.error().code, decoded.error().message));
            if (const auto* e = std::get_if<protocol::ProtocolError>(&*decoded)) {
                last_error_ = json::parse(msg.data.begin(), msg.data.end());
                last_reply_ = last_error_;
                if (e->fatal())
                    return std::unexpected(
                        fail(server_failure(*e).code, "fatal error: " + describe_error(*e)));
            } else if (std::holds_alternative<protocol::Shutdown>(*decoded)) {
                notes_ += " (the server is shutting down)";
            }
            return msg;
        }
    }

    /// A second hello: its welcome comes after the replies to everything sent before it.
    std::expected<void, StepFailure> barrier() {
        if (auto ok = conn_.send(conn_.hello_json()); !ok)
            return std::unexpected(fail(ok.error().code, ok.error().message));
        const auto deadline = Clock::now() + conn_.timeout();
        for (;;) {
            auto m = next(deadline);
            if (!m)
                return std::unexpected(m.error());
            if (m->binary)
                continue;
            if (auto d = decode_control(*m); d && std::holds_alternative<protocol::Welcome>(*d))
                return {};
        }
    }

    fs::path out_path(const std::string& p) const {
        const fs::path path(p);
        return path.is_absolute() ? path : out_dir_ / path;
    }

    std::string frame_text(const Frame& f) {
        const auto& h = f.header;
        return fmt::format("frame {}: {}x{} {}, state seq {}, server {:.1f} ms, {} bytes",
                           h.frame_number, h.width, h.height, describe_quality(h), h.state_seq,
                           h.server_ms, h.payload_size);
    }

    std::expected<std::string, StepFailure> save(const Step& step) {
        if (!step.spec.contains("save"))
            return std::string();
        const fs::path path = out_path(step.spec["save"]);
        if (auto ok =
                save_frame(last_frame_->payload(), last_frame_->header.encoding, path.string());
            !ok)
            return std::unexpected(fail(kExitOutput, ok.error()));
        return ", saved " + path.string();
    }

    void keep_named(const Step& step) {
        if (step.spec.contains("name") && last_frame_)
            named_[step.spec["name"]] = *last_frame_;
    }

    Result execute(const Step& step) {
        switch (step.kind) {
            case StepKind::load:
                return do_load(step);
            case StepKind::update:
                return do_update(step);
            case StepKind::render:
                return do_render(step);
            case StepKind::stream:
                return do_stream(step);
            case StepKind::wait:
                return do_wait(step);
            case StepKind::expect:
                return do_expect(step);
        }
        return std::unexpected(fail(kExitUsage, "unknown step"));
    }

    Result do_load(const Step& step) {
        const std::uint64_t seq = ++seq_;
        if (auto ok =
                conn_.send(protocol::Load{step.spec["dataset"].get<std::string>(), seq, false});
            !ok)
            return std::unexpected(fail(ok.error().code, ok.error().message));
        const auto deadline = Clock::now() + timeout(step);
        for (;;) {
            auto m = next(deadline);
            if (!m)
                return std::unexpected(m.error());
            if (m->binary)
                continue;
            // next() has decoded it (and kept an error as last_error_).
            const auto d = decode_control(*m);
            if (const auto* l = d ? std::get_if<protocol::Loaded>(&*d) : nullptr;
                l && l->seq == seq) {
                last_reply_ = json::parse(m->data.begin(), m->data.end());
                return fmt::format("loaded {} dims [{},{},{}]", l->id, l->dims[0], l->dims[1],
                                   l->dims[2]) +
                       notes_;
            }
            if (const auto* e = d ? std::get_if<protocol::ProtocolError>(&*d) : nullptr;
                e && (!e->seq || *e->seq == seq))
                return error_result(last_error_, "load");
        }
    }

    Result do_update(const Step& step) {
        std::uint64_t seq = 0;
        if (step.spec.contains("seq")) {
            seq = step.spec["seq"].get<std::uint64_t>();
            seq_ = std::max(seq_, seq);
        } else {
            seq = ++seq_;
        }
        if (auto ok = conn_.send(protocol::Update{seq, step.spec["scene"]}); !ok)
            return std::unexpected(fail(ok.error().code, ok.error().message));
        if (auto ok = barrier(); !ok)
            return std::unexpected(ok.error());
        if (!last_error_.is_null())
            return error_result(last_error_, fmt::format("update seq {}", seq));
        latest_update_ = seq;
        return fmt::format("seq {}", seq) + notes_;
    }

    Result do_render(const Step& step) {
        const std::uint64_t seq = ++seq_;
        json r{{"type", "render"}, {"seq", seq}};
        for (const char* k : {"level", "encoding", "quality"}) {
            if (step.spec.contains(k))
                r[k] = step.spec[k];
        }
        if (step.spec.contains("seq"))
            r["seq"] = step.spec["seq"];
        const std::uint64_t want = r["seq"].get<std::uint64_t>();
        if (auto ok = conn_.send(r); !ok)
            return std::unexpected(fail(ok.error().code, ok.error().message));
        const auto deadline = Clock::now() + timeout(step);
        for (;;) {
            auto m = next(deadline);
            if (!m)
                return std::unexpected(m.error());
            if (m->binary) {
                if (!last_frame_->header.streamed && last_frame_->header.request_seq == want) {
                    keep_named(step);
                    auto saved = save(step);
                    if (!saved)
                        return std::unexpected(saved.error());
                    return frame_text(*last_frame_) + *saved + notes_;
                }
                continue;
            }
            if (!last_error_.is_null() &&
                (!last_error_.contains("seq") || last_error_["seq"] == want))
                return error_result(last_error_, "render");
        }
    }

    Result do_stream(const Step& step) {
        const bool enabled = step.spec.value("enabled", true);
        json s{{"type", "stream"}, {"enabled", enabled}, {"seq", ++seq_}};
        if (step.spec.contains("lossless"))
            s["lossless"] = step.spec["lossless"];
        if (auto ok = conn_.send(s); !ok)
            return std::unexpected(fail(ok.error().code, ok.error().message));
        if (auto ok = barrier(); !ok)
            return std::unexpected(ok.error());
        if (!last_error_.is_null())
            return error_result(last_error_, "stream");
        return std::string(enabled ? "streaming" : "stopped") + notes_;
    }

    Result do_wait(const Step& step) {
        if (step.spec.contains("ms")) {
            const auto deadline = Clock::now() + std::chrono::microseconds(static_cast<long>(
                                                     step.spec["ms"].get<double>() * 1000.0));
            int frames = 0;
            for (;;) {
                auto m = next(deadline, true);
                if (!m)
                    return std::unexpected(m.error());
                if (m->data.empty() && !m->binary)
                    break;  // the pause is over
                frames += m->binary;
            }
            return frames ? fmt::format("{} frame(s) meanwhile, the last {}", frames,
                                        frame_text(*last_frame_)) +
                                notes_
                          : notes_;
        }
        const json& want = step.spec["frame"];
        auto matches = [&] {
            return last_frame_ && last_frame_->header.state_seq >= latest_update_ &&
                   frame_matches(want, last_frame_->header, latest_update_);
        };
        const auto t = timeout(step);
        const auto deadline = Clock::now() + t;
        int seen = 0;
        while (!matches()) {
            auto m = next(deadline, true);
            if (!m)
                return std::unexpected(m.error());
            if (m->data.empty() && !m->binary) {
                StepFailure f{kExitFailed,
                              {fmt::format("no frame of the latest state (seq {}) matching {} in "
                                           "{:.1f} s; {} frame(s) came",
                                           latest_update_, want.dump(), t.count() / 1000.0, seen)}};
                if (last_frame_)
                    f.lines.push_back("the last: " + frame_text(*last_frame_));
                return std::unexpected(f);
            }
            seen += m->binary;
        }
        keep_named(step);
        auto saved = save(step);
        if (!saved)
            return std::unexpected(saved.error());
        return frame_text(*last_frame_) + *saved + notes_;
    }

    std::expected<const Image*, StepFailure> decoded() {
        if (!last_frame_)
            return std::unexpected(fail(kExitFailed, "no frame has come yet"));
        if (!decoded_) {
            auto img = decode_image(last_frame_->payload());
            if (!img)
                return std::unexpected(fail(kExitProtocol, img.error()));
            decoded_ = std::move(*img);
        }
        return &*decoded_;
    }

    /// The last frame against a reference: a file (or, with --write-references, written to it)
    /// or an earlier named frame.
    std::expected<void, StepFailure> check_reference(const json& ref, std::vector<Mismatch>& bad,
                                                     std::vector<std::string>& said) {
        auto img = decoded();
        if (!img)
            return std::unexpected(img.error());
        Image reference;
        std::string label;
        if (ref.contains("frame")) {
            const std::string name = ref["frame"];
            const auto it = named_.find(name);
            if (it == named_.end())
                return std::unexpected(
                    fail(kExitFailed, fmt::format("no frame named \"{}\" has come", name)));
            auto r = decode_image(it->second.payload());
            if (!r)
                return std::unexpected(fail(kExitProtocol, r.error()));
            reference = std::move(*r);
            label = "frame \"" + name + "\"";
        } else {
            fs::path file(ref["file"].get<std::string>());
            if (file.is_relative())
                file = script_dir_ / file;
            if (write_references_) {
                if (auto ok = write_image(**img, file.string()); !ok)
                    return std::unexpected(fail(kExitOutput, ok.error()));
                said.push_back("wrote the reference " + file.string());
                return {};
            }
            auto r = read_image(file.string());
            if (!r) {
                return std::unexpected(
                    fail(kExitFailed, r.error() + " (make it with --write-references, or fix the "
                                                  "path: it is relative to the script's folder)"));
            }
            reference = std::move(*r);
            label = file.string();
        }
        auto d = compare_images(**img, reference);
        if (!d) {
            bad.push_back({"reference " + label, "the same size", d.error()});
            return {};
        }
        auto m = check_diff(ref, *d);
        for (auto& x : m)
            x.what += " (" + label + ")";
        bad.insert(bad.end(), m.begin(), m.end());
        said.push_back(
            fmt::format("against {}: max abs diff {}, PSNR {:.2f} dB", label, d->max_abs, d->psnr));
        return {};
    }

    Result do_expect(const Step& step) {
        std::vector<Mismatch> bad;
        std::vector<std::string> said;
        const json& s = step.spec;
        if (s.contains("error")) {
            auto m = check_error(s["error"], last_error_);
            bad.insert(bad.end(), m.begin(), m.end());
            if (!last_error_.is_null())
                said.push_back("error " + last_error_.value("code", ""));
        }
        if (s.contains("reply")) {
            auto m = check_subset(s["reply"], last_reply_, "reply");
            bad.insert(bad.end(), m.begin(), m.end());
        }
        if (s.contains("max_ms") && last_step_ms_ > s["max_ms"].get<double>()) {
            bad.push_back({"the previous step's time",
                           fmt::format("<= {} ms", s["max_ms"].get<double>()),
                           fmt::format("{:.1f} ms", last_step_ms_)});
        }
        if (s.contains("frame")) {
            if (!last_frame_)
                return std::unexpected(fail(kExitFailed, "expected a frame, but none has come"));
            auto m = check_frame(s["frame"], last_frame_->header, latest_update_);
            bad.insert(bad.end(), m.begin(), m.end());
        }
        if (s.contains("image")) {
            auto img = decoded();
            if (!img)
                return std::unexpected(img.error());
            const ImageStats st = image_stats(**img);
            auto m = check_image(s["image"], st);
            bad.insert(bad.end(), m.begin(), m.end());
            said.push_back(fmt::format("mean {:.2f} (rgb {:.2f} {:.2f} {:.2f}), lit {:.3f}",
                                       st.mean, st.mean_rgb[0], st.mean_rgb[1], st.mean_rgb[2],
                                       st.lit));
        }
        if (s.contains("reference")) {
            if (auto ok = check_reference(s["reference"], bad, said); !ok)
                return std::unexpected(ok.error());
        }
        std::string text;
        for (const auto& x : said)
            text += (text.empty() ? "" : "; ") + x;
        if (bad.empty())
            return text;
        StepFailure f{kExitFailed, {}};
        for (const auto& m : bad) {
            f.lines.push_back(fmt::format("{}: expected {}, got {}", m.what, m.expected, m.actual));
        }
        if (!text.empty())
            f.lines.push_back("measured: " + text);
        if (last_frame_ && (s.contains("frame") || s.contains("image")))
            f.lines.push_back("the last " + frame_text(*last_frame_));
        return std::unexpected(f);
    }

    Connection& conn_;
    std::vector<Step> steps_;
    fs::path script_dir_;
    fs::path out_dir_;
    bool write_references_ = false;
    std::size_t index_ = 0;
    std::uint64_t seq_ = 0;            // the last seq used in a message
    std::uint64_t latest_update_ = 0;  // the seq of the last update the server took
    std::optional<Frame> last_frame_;
    std::optional<Image> decoded_;
    std::map<std::string, Frame> named_;
    json last_reply_;
    json last_error_;  // the error of the current step (null: none)
    std::string notes_;
    double last_step_ms_ = 0.0;
};

}  // namespace

int script_main(int argc, char** argv) {
    ConnectOptions conn;
    std::string file, out_dir = ".";
    bool write_references = false;
    po::options_description opts("script options");
    opts.add_options()("help,h", "show this help")(
        "file", po::value(&file), "the script (JSON Lines; also the first positional argument)")(
        "out-dir", po::value(&out_dir)->default_value(out_dir),
        "folder for the files that steps \"save\" (relative names)")(
        "write-references", po::bool_switch(&write_references),
        "write the last frame to each reference.file instead of comparing (to make or renew "
        "references)")("check", "only parse and check the script; do not connect");
    add_connect_options(opts, conn);
    po::positional_options_description pos;
    pos.add("file", 1);
    po::variables_map vm;
    if (auto done = parse_command_line(
            kCmd, argc, argv, opts, vm,
            {std::string(
                 "Usage: tensorcast script FILE [options]\n\n"
                 "Runs a file of protocol steps against a server, reports each step as it\n"
                 "runs and stops at the first failed expectation with what was expected and\n"
                 "what came (exit 1). The connection says hello first; steps then load,\n"
                 "update, render, stream, wait and expect. After each update and stream a\n"
                 "second hello confirms that the server took it. A step that gets an error\n"
                 "fails the run (exit 4) unless the next step expects that error.\n\n") +
                 script_format_help() + "\nExample: client_cli/examples/phantom.jsonl\n\n",
             ""},
            &pos))
        return *done;
    if (file.empty())
        return usage_error(kCmd, "give the script file: tensorcast script FILE");
    std::ifstream in(file);
    if (!in)
        return usage_error(kCmd, fmt::format("cannot open {}", file));
    std::stringstream text;
    text << in.rdbuf();
    auto steps = parse_script(text.str());
    if (!steps) {
        std::cerr << "tensorcast script: " << file << ": " << steps.error() << "\n";
        return kExitUsage;
    }
    if (vm.count("check")) {
        std::cout << fmt::format("{}: {} steps, the format is good\n", file, steps->size());
        return kExitOk;
    }
    auto c = Connection::open(conn, std::string(kCmd));
    if (!c)
        return report(kCmd, c.error());
    std::cout << fmt::format("tensorcast script: {} ({} steps) on {} ({}, renderer {})\n", file,
                             steps->size(), conn.server, (*c)->welcome().server,
                             (*c)->welcome().renderer);
    std::cout.flush();
    fs::path dir = fs::path(file).parent_path();
    if (dir.empty())
        dir = ".";
    Runner runner(**c, std::move(*steps), dir, out_dir, write_references);
    const int rc = runner.run();
    (*c)->ws().close();
    return rc;
}

}  // namespace tc::cli
