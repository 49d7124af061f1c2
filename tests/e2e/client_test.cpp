// The tensorcast client's subcommands against the real tensorcast-server: script (the shipped
// example, failures, references), drive (frames saved without a display, a window under Xvfb),
// bench, datasets, TLS and tokens, and every --help.
#include <gtest/gtest.h>

#include <fcntl.h>
#include <sys/stat.h>

#include <algorithm>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <regex>
#include <sstream>
#include <thread>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "e2e/e2e_support.hpp"
#include "frame_output.hpp"
#include "ws_client.hpp"

namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using namespace tc::e2e;
using nlohmann::json;

const std::string kCli = TENSORCAST_CLIENT_BIN;
const std::string kExample = TENSORCAST_SOURCE_DIR "/client_cli/examples/phantom.jsonl";

void write_file(const std::string& path, const std::string& text) {
    std::ofstream(path) << text;
}

/// The output's lines that start with `prefix`.
std::vector<std::string> lines_starting(const std::string& text, const std::string& prefix) {
    std::vector<std::string> out;
    std::istringstream in(text);
    for (std::string l; std::getline(in, l);) {
        if (l.rfind(prefix, 0) == 0)
            out.push_back(l);
    }
    return out;
}

TEST(ClientCli, EveryCommandHasATrueHelp) {
    const std::map<std::string, std::vector<std::string>> options{
        {"render",
         {"--out", "--encoding", "--quality", "--level", "--dataset", "--size", "--eye", "--target",
          "--up", "--fov", "--fa-low", "--preset", "--samples-per-voxel", "--scene", ".tif",
          ".exr"}},
        {"script",
         {"--out-dir", "--write-references", "--check", "\"step\":\"load\"", "\"step\":\"expect\"",
          "state_seq", "psnr_min", "max_abs_diff", "phantom.jsonl"}},
        {"drive",
         {"--out", "--pattern", "--save", "--no-window", "--lossless", "--max-rate", "--orbit-step",
          "Keys:", "printf 'aaww+q'"}},
        {"bench", {"--steps", "--rate", "--turns", "--pitch", "--json", "--max-p95-ms", "p95"}},
        {"datasets", {"--json"}},
    };
    for (const auto& [cmd, opts] : options) {
        const auto r = run(fmt::format("{} {} --help", kCli, cmd));
        EXPECT_EQ(r.status, 0) << cmd;
        EXPECT_NE(r.output.find("Usage: tensorcast " + cmd), std::string::npos) << cmd;
        // Every command takes the connection options and documents the exit codes.
        for (const std::string& o :
             {std::string("--server"), std::string("--token-file"), std::string("--ca"),
              std::string("--insecure"), std::string("--timeout"), std::string("TENSORCAST_TOKEN"),
              std::string("Exit codes: 0"), std::string("3 cannot connect")}) {
            EXPECT_NE(r.output.find(o), std::string::npos) << cmd << " --help lacks " << o;
        }
        for (const auto& o : opts)
            EXPECT_NE(r.output.find(o), std::string::npos) << cmd << " --help lacks " << o;
    }
    const auto top = run(kCli + " --help");
    EXPECT_EQ(top.status, 0);
    for (const auto& [cmd, opts] : options)
        EXPECT_NE(top.output.find("  " + cmd + " "), std::string::npos) << cmd;
    EXPECT_EQ(run(kCli + " --version").status, 0);
    const auto none = run(kCli);
    EXPECT_EQ(none.status, 2);
    const auto unknown = run(kCli + " fly");
    EXPECT_EQ(unknown.status, 2);
    EXPECT_NE(unknown.output.find("unknown command \"fly\""), std::string::npos);
}

TEST(ClientCli, UsageErrorsAreExit2AndUnreachableServersExit3) {
    const std::string nowhere = "--server ws://127.0.0.1:1 --timeout 5";
    for (const std::string& cmd : {fmt::format("{} datasets {}", kCli, nowhere),
                                   fmt::format("{} bench --steps 2 {}", kCli, nowhere),
                                   fmt::format("{} drive --no-window --out {} {} < /dev/null", kCli,
                                               temp_path("none"), nowhere),
                                   fmt::format("{} script {} {}", kCli, kExample, nowhere)}) {
        const auto r = run(cmd);
        EXPECT_EQ(r.status, 3) << cmd << "\n" << r.output;
        EXPECT_NE(r.output.find("cannot connect"), std::string::npos) << r.output;
        EXPECT_NE(r.output.find("Is the server running?"), std::string::npos) << r.output;
    }
    struct Usage {
        std::string args, says;
    };
    const TempDir dir("usage");
    write_file(dir / "scene.json", R"({"viewport": {"width": "wide"}})");
    write_file(dir / "bad.jsonl",
               "{\"step\":\"load\",\"dataset\":\"phantom\"}\n\n{\"step\":\"jump\"}\n");
    for (const Usage& u : std::vector<Usage>{
             {"bench --steps 0", "--steps"},
             {"bench --size 10", "--size"},
             {"drive --save some", "--save"},
             {"drive --pattern f_%s.png", "--pattern"},
             {"drive --pattern f_%d.gif", ".png, .jpg, .tif or .exr"},
             {"render --out a.bmp", "--out"},
             // The scene is checked before anything is sent.
             {"drive --scene " + (dir / "scene.json"),
              "scene.json: scene.viewport.width: must be an integer"},
             {"render --out a.png --eye 1,2,3 --target 1,2,3", "must differ from camera.eye"},
             {"render --out a.png --level best", "--level"},
             {"render --bogus", "unrecognised option"},
             {"script", "give the script file"},
             {"script /nonexistent.jsonl", "cannot open"},
             {"script " + (dir / "bad.jsonl"), "line 3: unknown step \"jump\""},
             {"datasets --server http://x", "ws://"},
             {"datasets --token-file /nonexistent", "cannot read a token"},
         }) {
        const auto r = run(fmt::format("{} {}", kCli, u.args));
        EXPECT_EQ(r.status, 2) << u.args << "\n" << r.output;
        EXPECT_NE(r.output.find(u.says), std::string::npos) << u.args << "\n" << r.output;
    }
    const auto check = run(fmt::format("{} script --check {}", kCli, kExample));
    EXPECT_EQ(check.status, 0) << check.output;
    EXPECT_NE(check.output.find("the format is good"), std::string::npos);
}

TEST(ClientDatasets, ListsIdsAndTitlesAsATableAndAsJson) {
    const TempDir dir("datasets");
    write_file(
        dir / "catalog.json",
        R"({"datasets":[{"id":"coarse","title":"Coarse phantom","kind":"phantom","dims":[20,24,18],"spacing_mm":8}]})");
    Server server({"--catalog", dir / "catalog.json"});
    ASSERT_TRUE(server.ready());
    const auto table = run(fmt::format("{} datasets --server {}", kCli, server.url()));
    ASSERT_EQ(table.status, 0) << table.output;
    EXPECT_TRUE(std::regex_search(table.output, std::regex("phantom +Synthetic brain phantom")))
        << table.output;
    EXPECT_TRUE(std::regex_search(table.output, std::regex("coarse +Coarse phantom")));
    EXPECT_NE(table.output.find("2 dataset(s)"), std::string::npos);
    const auto js =
        run(fmt::format("({} datasets --json --server {} 2>/dev/null)", kCli, server.url()));
    ASSERT_EQ(js.status, 0) << js.output;
    const auto list = json::parse(js.output);
    ASSERT_EQ(list.size(), 2u);
    EXPECT_EQ(list[0]["id"], "phantom");
    EXPECT_EQ(list[1]["id"], "coarse");
    EXPECT_EQ(list[1]["title"], "Coarse phantom");
}

TEST(ClientScript, TheShippedExamplePassesAgainstThePhantom) {
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir out("script_example");
    const auto r = run(fmt::format("{} script {} --server {} --out-dir {}", kCli, kExample,
                                   server.url(), out.path));
    std::printf("%s", r.output.c_str());
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("tensorcast script: passed"), std::string::npos);
    // Each step is reported with its number, line, what it did and its time.
    EXPECT_TRUE(std::regex_search(r.output, std::regex(R"(\[ 1\] line 4 +load phantom: ok \()")))
        << r.output;
    EXPECT_NE(r.output.find("expect error: ok"), std::string::npos);
    EXPECT_NE(r.output.find("(the next step expects one)"), std::string::npos);
    EXPECT_NE(r.output.find("against frame \"still\": max abs diff 0"), std::string::npos);
    auto saved = tc::cli::read_image(out / "phantom_stream.png");
    ASSERT_TRUE(saved) << saved.error();
    EXPECT_EQ(saved->width, 160);
    EXPECT_EQ(saved->height, 120);
    EXPECT_EQ(server.stop(), 0);
}

TEST(ClientScript, FailuresSayWhatWasExpectedAndWhatCame) {
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir dir("script_fail");
    // A failed expectation: exit 1 at that step; later steps do not run.
    write_file(dir / "width.jsonl",
               "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
               "{\"step\":\"update\",\"scene\":{\"viewport\":{\"width\":64,\"height\":48}}}\n"
               "# the next line is wrong on purpose\n"
               "{\"step\":\"render\",\"level\":\"lossless\"}\n"
               "{\"step\":\"expect\",\"frame\":{\"width\":65,\"height\":48}}\n"
               "{\"step\":\"render\",\"level\":\"full\",\"name\":\"never\"}\n");
    auto r = run(fmt::format("{} script {} --server {}", kCli, dir / "width.jsonl", server.url()));
    EXPECT_EQ(r.status, 1) << r.output;
    EXPECT_NE(r.output.find("frame.width: expected 65, got 64"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("FAILED at step 4 (line 5); 3 of 5 steps passed"), std::string::npos)
        << r.output;
    EXPECT_NE(r.output.find("the step: {\"step\":\"expect\""), std::string::npos);
    EXPECT_EQ(r.output.find("\"never\""), std::string::npos) << "stopped at the failure";

    // An error nobody expected: exit 4 with the server's words.
    write_file(dir / "error.jsonl",
               "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
               "{\"step\":\"update\",\"scene\":{\"viewport\":{\"width\":0}}}\n");
    r = run(fmt::format("{} script {} --server {}", kCli, dir / "error.jsonl", server.url()));
    EXPECT_EQ(r.status, 4) << r.output;
    EXPECT_NE(r.output.find("the server answered: bad_field: scene.viewport.width"),
              std::string::npos)
        << r.output;

    // An expected error that does not come, and errors that do (render before load).
    write_file(
        dir / "expected.jsonl",
        "{\"step\":\"render\"}\n"
        "{\"step\":\"expect\",\"error\":\"no_dataset\"}\n"
        "{\"step\":\"load\",\"dataset\":\"nope\"}\n"
        "{\"step\":\"expect\",\"error\":{\"code\":\"unknown_dataset\",\"field\":\"dataset\"}}\n"
        "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
        "{\"step\":\"update\",\"scene\":{\"viewport\":{\"width\":32}}}\n"
        "{\"step\":\"expect\",\"error\":\"bad_field\"}\n");
    r = run(fmt::format("{} script {} --server {}", kCli, dir / "expected.jsonl", server.url()));
    EXPECT_EQ(r.status, 1) << r.output;
    EXPECT_NE(r.output.find("[ 2] line 2   expect error: ok"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("[ 4] line 4   expect error: ok"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("error: expected bad_field, got no error"), std::string::npos)
        << r.output;

    // A wait for a frame that never comes (no stream) times out as a failed step.
    write_file(dir / "wait.jsonl",
               "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
               "{\"step\":\"wait\",\"frame\":{\"level\":\"lossless\"},\"timeout_s\":0.5}\n");
    r = run(fmt::format("{} script {} --server {}", kCli, dir / "wait.jsonl", server.url()));
    EXPECT_EQ(r.status, 1) << r.output;
    EXPECT_NE(r.output.find("no frame of the latest state"), std::string::npos) << r.output;
}

TEST(ClientScript, ReferenceFilesAreWrittenThenCompared) {
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir dir("script_ref");
    const std::string steps =
        "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
        "{\"step\":\"update\",\"scene\":{\"viewport\":{\"width\":80,\"height\":60}%s}}\n"
        "{\"step\":\"render\",\"level\":\"lossless\"}\n"
        "{\"step\":\"expect\",\"reference\":{\"file\":\"refs/view.png\",\"max_abs_diff\":0}}\n";
    auto with = [&](const std::string& extra) {
        std::string s = steps;
        s.replace(s.find("%s"), 2, extra);
        return s;
    };
    write_file(dir / "ref.jsonl", with(""));
    // Without the reference the failure says how to make it.
    auto r = run(fmt::format("{} script {} --server {}", kCli, dir / "ref.jsonl", server.url()));
    EXPECT_EQ(r.status, 1) << r.output;
    EXPECT_NE(r.output.find("--write-references"), std::string::npos) << r.output;
    r = run(fmt::format("{} script {} --server {} --write-references", kCli, dir / "ref.jsonl",
                        server.url()));
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("wrote the reference"), std::string::npos);
    ASSERT_TRUE(fs::exists(dir / "refs/view.png")) << "relative to the script's folder";
    r = run(fmt::format("{} script {} --server {}", kCli, dir / "ref.jsonl", server.url()));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("max abs diff 0, PSNR inf dB"), std::string::npos) << r.output;
    // Another view against the same reference fails with the measured difference.
    write_file(dir / "ref.jsonl", with(",\"dti\":{\"filters\":[{\"direction\":[0,0,1]}]}"));
    r = run(fmt::format("{} script {} --server {}", kCli, dir / "ref.jsonl", server.url()));
    EXPECT_EQ(r.status, 1) << r.output;
    EXPECT_TRUE(
        std::regex_search(r.output, std::regex(R"(reference: max abs difference \(.*view.png\): )"
                                               R"(expected <= 0, got [1-9][0-9]* \(PSNR)")))
        << r.output;
}

TEST(ClientBench, ReportsSaneStatistics) {
    Server server;
    ASSERT_TRUE(server.ready());
    const auto r = run(
        fmt::format("({} bench --server {} --size 96x96 --steps 12 --rate 20 --json 2>/dev/null)",
                    kCli, server.url()));
    ASSERT_EQ(r.status, 0) << r.output;
    const json b = json::parse(r.output);
    EXPECT_EQ(b["steps"], 12);
    EXPECT_EQ(b["updates"]["sent"], 12);
    EXPECT_EQ(b["updates"]["shown"], 12);
    const json& lat = b["latency_ms"];
    EXPECT_EQ(lat["count"], 12) << "one latency per update";
    for (const char* s : {"latency_ms", "server_ms", "render_ms", "encode_ms"}) {
        const json& x = b[s];
        EXPECT_GT(x["min"].get<double>(), 0.0) << s;
        EXPECT_LE(x["min"], x["p50"]) << s;
        EXPECT_LE(x["p50"], x["p95"]) << s;
        EXPECT_LE(x["p95"], x["p99"]) << s;
        EXPECT_LE(x["p99"], x["max"]) << s;
        EXPECT_LE(x["min"], x["mean"]) << s;
        EXPECT_LE(x["mean"], x["max"]) << s;
    }
    const int frames = b["frames"];
    EXPECT_GE(frames, 1);
    EXPECT_LE(frames, 12 + 2) << "at most a frame per update, and the first";
    EXPECT_EQ(b["server_ms"]["count"], frames);
    EXPECT_EQ(b["levels"]["interactive"].get<int>() + b["levels"]["full"].get<int>() +
                  b["levels"]["lossless"].get<int>(),
              frames);
    EXPECT_GT(b["fps"].get<double>(), 0.0);
    EXPECT_GT(b["bytes"]["total"].get<double>(), 0.0);
    EXPECT_NEAR(b["bytes"]["per_frame"].get<double>() * frames, b["bytes"]["total"].get<double>(),
                1.0);
    EXPECT_LT(lat["p50"].get<double>(), 30000.0);
    EXPECT_EQ(b["ok"], true);

    const auto text = run(
        fmt::format("{} bench --server {} --size 64x64 --steps 6 --rate 30", kCli, server.url()));
    ASSERT_EQ(text.status, 0) << text.output;
    for (const char* want :
         {"count      min     mean      p50      p95      p99      max", "latency ms        6",
          "server ms", "net+client", "fps", "updates  6 sent, 6 shown", "server's share"}) {
        EXPECT_NE(text.output.find(want), std::string::npos) << want << "\n" << text.output;
    }
    const auto strict =
        run(fmt::format("{} bench --server {} --size 64x64 --steps 3 --rate 30 --max-p95-ms 0.0001",
                        kCli, server.url()));
    EXPECT_EQ(strict.status, 1) << strict.output;
    EXPECT_NE(strict.output.find("PROBLEM: p95 latency"), std::string::npos) << strict.output;
}

/// The saved frames of a drive run, in order.
std::vector<std::string> saved_frames(const std::string& dir) {
    std::vector<std::string> files;
    for (const auto& e : fs::directory_iterator(dir))
        files.push_back(e.path().string());
    std::sort(files.begin(), files.end());
    return files;
}

TEST(ClientDrive, WithoutADisplayFramesAreSavedAndKeysMoveTheCamera) {
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir dir("drive_saved");
    const auto r = run(fmt::format(
        "printf 'dd1+q' | env -u DISPLAY -u WAYLAND_DISPLAY {} drive --server {} --size 96x72 "
        "--out {}",
        kCli, server.url(), dir / "frames"));
    std::printf("%s", r.output.c_str());
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("no window: no display"), std::string::npos);
    EXPECT_NE(r.output.find("saving all frames into"), std::string::npos);
    EXPECT_EQ(count(r.output, "action orbit_right"), 2u);
    EXPECT_EQ(count(r.output, "action toggle_filter_x"), 1u);
    EXPECT_EQ(count(r.output, "action zoom_in"), 1u);
    EXPECT_EQ(count(r.output, "action quit"), 1u);
    // Every key's update, each shown by a frame; the status tells levels and lossy/lossless.
    EXPECT_EQ(lines_starting(r.output, "update seq").size(), 4u) << r.output;
    EXPECT_NE(r.output.find("update seq 5: dti"), std::string::npos) << r.output;
    const auto frames = lines_starting(r.output, "frame ");
    ASSERT_GE(frames.size(), 5u);
    EXPECT_NE(r.output.find(": interactive lossy JPEG 4:2:0 96x72"), std::string::npos);
    EXPECT_NE(frames.back().find(": full lossy JPEG 4:4:4 96x72, state seq 6"), std::string::npos)
        << "drive quits on the settled frame of the last key: " << frames.back();
    EXPECT_TRUE(std::regex_search(r.output, std::regex(R"(latency [0-9.]+ ms, fps [0-9.]+)")));
    EXPECT_NE(r.output.find("latency p50"), std::string::npos);
    // The frames are on disk, numbered; the keys changed the view.
    const auto files = saved_frames(dir / "frames");
    ASSERT_EQ(files.size(), frames.size());
    EXPECT_EQ(fs::path(files.front()).filename(), "frame_00001.png");
    auto first = tc::cli::read_image(files.front());
    auto last = tc::cli::read_image(files.back());
    ASSERT_TRUE(first && last);
    EXPECT_EQ(first->width, 96);
    auto d = tc::cli::compare_images(*first, *last);
    ASSERT_TRUE(d);
    EXPECT_GT(d->max_abs, 60) << "orbit, filter and zoom change the picture";

    // Without --out the frames go to ./tensorcast-frames, and drive says so; with --save settled
    // only the full frames are kept; end of input ends the session like q.
    const TempDir cwd("drive_cwd");
    const auto r2 = run(fmt::format(
        "cd {} && printf 'a' | env -u DISPLAY {} drive --server {} --size 64x48 --save settled "
        "--pattern 'f_%03d.jpg'",
        cwd.path, kCli, server.url()));
    ASSERT_EQ(r2.status, 0) << r2.output;
    EXPECT_NE(r2.output.find("tensorcast-frames"), std::string::npos) << r2.output;
    const auto kept = saved_frames(cwd / "tensorcast-frames");
    ASSERT_FALSE(kept.empty());
    for (const auto& f : kept)
        EXPECT_EQ(fs::path(f).extension(), ".jpg");
    EXPECT_LT(kept.size(), lines_starting(r2.output, "frame ").size())
        << "interactive frames are not saved";
}

/// Xvfb on a free display number, stopped when destroyed.
class Xvfb {
  public:
    Xvfb() {
        if (run("command -v Xvfb").status != 0)
            return;
        for (int n = 90; n < 190; ++n) {
            if (fs::exists(fmt::format("/tmp/.X{}-lock", n)) ||
                fs::exists(fmt::format("/tmp/.X11-unix/X{}", n)))
                continue;
            std::vector<std::string> args{"/usr/bin/env", "Xvfb", fmt::format(":{}", n),
                                          "-screen",      "0",    "640x480x24",
                                          "-nolisten",    "tcp"};
            std::vector<char*> argv;
            for (auto& a : args)
                argv.push_back(a.data());
            argv.push_back(nullptr);
            posix_spawn_file_actions_t fa;
            posix_spawn_file_actions_init(&fa);
            posix_spawn_file_actions_addopen(&fa, STDOUT_FILENO, "/dev/null", O_WRONLY, 0);
            posix_spawn_file_actions_addopen(&fa, STDERR_FILENO, "/dev/null", O_WRONLY, 0);
            const int rc = posix_spawn(&pid_, argv[0], &fa, nullptr, argv.data(), environ);
            posix_spawn_file_actions_destroy(&fa);
            if (rc != 0) {
                pid_ = -1;
                return;
            }
            for (int i = 0; i < 100; ++i) {
                if (fs::exists(fmt::format("/tmp/.X11-unix/X{}", n))) {
                    display_ = fmt::format(":{}", n);
                    return;
                }
                int st = 0;
                if (::waitpid(pid_, &st, WNOHANG) == pid_) {
                    pid_ = -1;
                    break;  // it exited (the number was taken): try the next
                }
                std::this_thread::sleep_for(50ms);
            }
            if (pid_ > 0)
                return;
        }
    }
    ~Xvfb() {
        if (pid_ > 0) {
            ::kill(pid_, SIGTERM);
            int st = 0;
            ::waitpid(pid_, &st, 0);
        }
    }
    /// ":N", or empty when Xvfb is not installed or did not start.
    const std::string& display() const { return display_; }

  private:
    pid_t pid_ = -1;
    std::string display_;
};

TEST(ClientDrive, InAWindowUnderXvfb) {
    Xvfb x;
    if (x.display().empty())
        GTEST_SKIP() << "Xvfb is not installed (Debian package xvfb; deploy/setup.sh installs it)";
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir dir("drive_window");
    // Keys from standard input drive the window path too.
    const auto r =
        run(fmt::format("printf 'ddq' | DISPLAY={} {} drive --server {} --size 96x72 "
                        "--out {}",
                        x.display(), kCli, server.url(), dir / "frames"));
    std::printf("%s", r.output.c_str());
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("showing frames in a window (x11, 96x72)"), std::string::npos)
        << r.output;
    EXPECT_EQ(count(r.output, "action orbit_right"), 2u);
    EXPECT_FALSE(saved_frames(dir / "frames").empty()) << "--out saves beside the window";

    // The window's own keys (sent by xdotool, when installed): with a window, the end of
    // standard input does not end the session; q in the window does.
    if (run("command -v xdotool").status != 0) {
        std::printf("xdotool is not installed: the window's keys are not tested\n");
        return;
    }
    const std::string log = dir / "window.log";
    const auto w = run(fmt::format(
        "export DISPLAY={d}; ({cli} drive --server {url} --size 96x72 < /dev/null > {log} 2>&1; "
        "echo $? > {log}.rc) & "
        "W=$(timeout 20 xdotool search --sync --name 'tensorcast drive' | head -1); "
        "xdotool mousemove --window $W 20 20; sleep 0.5; xdotool key --delay 150 d 1 o; sleep 1; "
        "xdotool key q; wait",
        fmt::arg("d", x.display()), fmt::arg("cli", kCli), fmt::arg("url", server.url()),
        fmt::arg("log", log)));
    std::ifstream in(log);
    const std::string out((std::istreambuf_iterator<char>(in)), {});
    std::ifstream rc_in(log + ".rc");
    int rc = -1;
    rc_in >> rc;
    std::printf("%s", out.c_str());
    EXPECT_EQ(rc, 0) << w.output << out;
    EXPECT_EQ(count(out, "action orbit_right"), 1u) << out;
    EXPECT_EQ(count(out, "action toggle_filter_x"), 1u) << out;
    EXPECT_EQ(count(out, "action toggle_lens"), 1u) << out;
    EXPECT_EQ(count(out, "action quit"), 1u) << out;
    EXPECT_NE(out.find("lens on"), std::string::npos);
}

TEST(ClientTls, WssWithTheDevelopmentCertificateAndTokens) {
    const TempDir dir("tls");
    const auto cert =
        run(fmt::format("bash {}/deploy/make-dev-cert.sh {}", TENSORCAST_SOURCE_DIR, dir / "cert"));
    ASSERT_EQ(cert.status, 0) << cert.output;
    const auto made = run(fmt::format("{} token dr-lee viewer", TENSORCAST_SERVER_BIN));
    ASSERT_EQ(made.status, 0) << made.output;
    const auto nl = made.output.find('\n');
    const std::string token = made.output.substr(0, nl);
    write_file(dir / "tokens.json",
               json{{"tokens", {json::parse(made.output.substr(nl + 1))}}}.dump());
    Server server({"--tokens", dir / "tokens.json", "--tls-cert", dir / "cert/cert.pem",
                   "--tls-key", dir / "cert/key.pem"});
    ASSERT_TRUE(server.ready()) << (server.lines().empty() ? "" : server.lines()[0]);
    ASSERT_EQ(server.url().rfind("wss://", 0), 0u);
    const std::string ca = "--ca " + (dir / "cert/cert.pem");
    const std::string env = fmt::format("env TENSORCAST_TOKEN={}", token);

    // The self-signed certificate is not trusted without --ca; the error says what to do.
    auto r = run(fmt::format("{} {} datasets --server {}", env, kCli, server.url()));
    EXPECT_EQ(r.status, 3) << r.output;
    EXPECT_NE(r.output.find("not trusted"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("--ca FILE"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("--insecure"), std::string::npos) << r.output;
    // --ca trusts it; the token from the environment.
    r = run(fmt::format("{} {} datasets --server {} {}", env, kCli, server.url(), ca));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("you are dr-lee, viewer"), std::string::npos) << r.output;
    // The token from a file (first line); a file others can read gets a warning.
    write_file(dir / "token", token + "\n");
    ::chmod((dir / "token").c_str(), 0600);
    r = run(fmt::format("env -u TENSORCAST_TOKEN {} datasets --server {} {} --token-file {}", kCli,
                        server.url(), ca, dir / "token"));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_EQ(r.output.find("can be read by other users"), std::string::npos) << r.output;
    ::chmod((dir / "token").c_str(), 0644);
    r = run(fmt::format("env -u TENSORCAST_TOKEN {} datasets --server {} {} --token-file {}", kCli,
                        server.url(), ca, dir / "token"));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("can be read by other users; chmod 600"), std::string::npos);
    // --insecure skips verification, loudly.
    r = run(fmt::format("{} {} datasets --server {} --insecure", env, kCli, server.url()));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("WARNING: --insecure"), std::string::npos) << r.output;
    // No token, or a wrong one: refused (exit 3), with where a token comes from.
    r = run(
        fmt::format("env -u TENSORCAST_TOKEN {} datasets --server {} {}", kCli, server.url(), ca));
    EXPECT_EQ(r.status, 3) << r.output;
    EXPECT_NE(r.output.find("refused the token"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("TENSORCAST_TOKEN"), std::string::npos) << r.output;
    r = run(fmt::format("env TENSORCAST_TOKEN=not-the-token-at-all {} datasets --server {} {}",
                        kCli, server.url(), ca));
    EXPECT_EQ(r.status, 3) << r.output;
    // ws:// to the TLS port: the hint names wss://.
    r = run(fmt::format("{} {} datasets --server ws://127.0.0.1:{}", env, kCli, server.port()));
    EXPECT_EQ(r.status, 3) << r.output;
    EXPECT_NE(r.output.find("connect with wss://"), std::string::npos) << r.output;
    // Every command speaks TLS: a frame and a script over wss.
    r = run(fmt::format("{} {} render --server {} {} --size 64x48 --out {}", env, kCli,
                        server.url(), ca, dir / "frame.png"));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_TRUE(tc::cli::read_image(dir / "frame.png"));
    write_file(dir / "s.jsonl",
               "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
               "{\"step\":\"update\",\"scene\":{\"viewport\":{\"width\":32,\"height\":32}}}\n"
               "{\"step\":\"render\",\"level\":\"full\"}\n"
               "{\"step\":\"expect\",\"frame\":{\"width\":32,\"encoding\":\"jpeg\"}}\n");
    r = run(fmt::format("{} {} script {} --server {} {}", env, kCli, dir / "s.jsonl", server.url(),
                        ca));
    EXPECT_EQ(r.status, 0) << r.output;

    // The library: WsClient with TlsOptions.
    tc::client::WsClient c(tc::client::TlsOptions{dir / "cert/cert.pem", false});
    auto ok = c.connect({"127.0.0.1", std::to_string(server.port()), "/v1", true}, 10s);
    ASSERT_TRUE(ok) << ok.error();
    EXPECT_TRUE(c.tls());
    ASSERT_TRUE(c.send_json({{"type", "hello"}, {"protocol", 1}, {"token", token}}, 5s));
    auto w = c.read_json(10s);
    ASSERT_TRUE(w) << w.error();
    EXPECT_EQ((*w)["type"], "welcome");
    EXPECT_NE(std::find((*w)["capabilities"]["features"].begin(),
                        (*w)["capabilities"]["features"].end(), "tls"),
              (*w)["capabilities"]["features"].end());
    // poll() waits without closing the connection.
    auto nothing = c.poll(50ms);
    ASSERT_TRUE(nothing) << nothing.error();
    EXPECT_FALSE(nothing->has_value());
    ASSERT_TRUE(c.send_json({{"type", "hello"}, {"protocol", 1}, {"token", token}}, 5s));
    auto again = c.read_json(10s);
    ASSERT_TRUE(again) << again.error();
    EXPECT_EQ((*again)["type"], "welcome");
    tc::client::WsClient untrusting;  // the system's CAs do not know the certificate
    EXPECT_FALSE(
        untrusting.connect({"127.0.0.1", std::to_string(server.port()), "/v1", true}, 10s));
    auto url = tc::client::parse_url("wss://[::1]:9/v1");
    ASSERT_TRUE(url);
    EXPECT_TRUE(url->tls);
    EXPECT_EQ(url->to_string(), "wss://[::1]:9/v1");
}

TEST(ClientRender, WritesTheFormatTheExtensionNames) {
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir dir("render_formats");
    write_file(dir / "scene.json", R"({"background":[0.2,0.2,0.2,1]})");
    for (const char* ext : {"png", "jpg", "tif", "exr"}) {
        const std::string out = dir / fmt::format("frame.{}", ext);
        const auto r =
            run(fmt::format("{} render --server {} --size 48x32 --level full --scene {} "
                            "--out {}",
                            kCli, server.url(), dir / "scene.json", out));
        ASSERT_EQ(r.status, 0) << r.output;
        EXPECT_NE(r.output.find("full lossy JPEG 4:4:4"), std::string::npos) << r.output;
        auto img = tc::cli::read_image(out);
        ASSERT_TRUE(img) << img.error();
        EXPECT_EQ(img->width, 48);
        EXPECT_EQ(img->height, 32);
        // The scene file's grey background is there (corners), whatever the format.
        EXPECT_NEAR(img->rgba[0], 51, 3) << ext;
    }
    const auto lossless =
        run(fmt::format("{} render --server {} --size 48x32 --level lossless "
                        "--out {}",
                        kCli, server.url(), dir / "l.png"));
    ASSERT_EQ(lossless.status, 0) << lossless.output;
    EXPECT_NE(lossless.output.find("lossless PNG"), std::string::npos) << lossless.output;
}

}  // namespace
