// The real binaries: tensorcast-server on a free loopback port, the tensorcast client against
// it, and the frame checked as a user would see it.
#include <gtest/gtest.h>

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <thread>

#include <fmt/format.h>
#include <glm/matrix.hpp>

#include "codec/encoder.hpp"
#include "e2e/e2e_support.hpp"
#include "raycast/tensor_solvers.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "volume/dti_fit.hpp"
#include "volume/nifti_io.hpp"
#include "ws_client.hpp"

namespace {

using namespace std::chrono_literals;

using namespace tc::e2e;

TEST(EndToEnd, ClientRendersThePhantomToAPng) {
    Server server;
    ASSERT_GT(server.port(), 0) << "first line: "
                                << (server.lines().empty() ? "" : server.lines()[0]);
    ASSERT_TRUE(server.ready());
    // The ready line tells the user the exact client command to run.
    EXPECT_NE(server.lines()[1].find("Render a frame"), std::string::npos);
    const std::string out = temp_path("frame.png");
    const CommandResult r =
        run(fmt::format("{} render --server {} --dataset phantom --size 200x150 --out {}",
                        TENSORCAST_CLIENT_BIN, server.url(), out));
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("200x150 png"), std::string::npos) << r.output;
    std::ifstream f(out, std::ios::binary);
    const std::vector<std::uint8_t> bytes((std::istreambuf_iterator<char>(f)), {});
    auto img = tc::decode_image(bytes);
    ASSERT_TRUE(img) << img.error();
    EXPECT_EQ(img->width, 200);
    EXPECT_EQ(img->height, 150);
    // It shows the phantom: lit pixels, among them red-, green- and blue-dominant ones.
    int lit = 0, red = 0, green = 0, blue = 0;
    for (std::size_t i = 0; i < img->rgba.size(); i += 4) {
        const int rr = img->rgba[i], g = img->rgba[i + 1], b = img->rgba[i + 2];
        if (rr + g + b < 60)
            continue;
        ++lit;
        red += rr > g && rr > b;
        green += g > rr && g > b;
        blue += b > rr && b > g;
    }
    EXPECT_GT(lit, 200);
    EXPECT_GT(red, 20);
    EXPECT_GT(green, 20);
    EXPECT_GT(blue, 20);
    std::filesystem::remove(out);
    EXPECT_EQ(server.stop(), 0);
}

TEST(EndToEnd, MalformedMessageGetsAnErrorAndTheConnectionRenders) {
    Server server;
    ASSERT_GT(server.port(), 0);
    tc::client::WsClient c;
    ASSERT_TRUE(c.connect({"127.0.0.1", std::to_string(server.port()), "/v1"}, 10s));
    ASSERT_TRUE(c.send_text("{\"type\": \"hello\", \"protocol\": 1", 5s));  // truncated JSON
    auto e = c.read_json(10s);
    ASSERT_TRUE(e) << e.error();
    EXPECT_EQ((*e)["type"], "error");
    EXPECT_EQ((*e)["code"], "bad_json");
    ASSERT_TRUE(c.send_text(R"({"type":"hello","protocol":1,"client":"e2e"})", 5s));
    auto w = c.read_json(10s);
    ASSERT_TRUE(w);
    EXPECT_EQ((*w)["type"], "welcome");
    EXPECT_NE((*w)["renderer"].get<std::string>(), "");
    ASSERT_TRUE(c.send_text(R"({"type":"load","dataset":"phantom"})", 5s));
    auto l = c.read_json(30s);
    ASSERT_TRUE(l);
    ASSERT_EQ((*l)["type"], "loaded") << l->dump();
    ASSERT_TRUE(c.send_text(
        R"({"type":"update","seq":5,"scene":{"viewport":{"width":64,"height":48}}})", 5s));
    ASSERT_TRUE(c.send_text(R"({"type":"render","seq":6})", 5s));
    auto m = c.read(30s);
    ASSERT_TRUE(m) << m.error();
    ASSERT_TRUE(m->binary);
    auto frame = tc::protocol::decode_frame(m->data);
    ASSERT_TRUE(frame) << frame.error();
    EXPECT_EQ(frame->header.width, 64u);
    EXPECT_EQ(frame->header.state_seq, 5u);
    auto img = tc::decode_image(frame->payload);
    ASSERT_TRUE(img);
    EXPECT_EQ(img->height, 48);
}

TEST(EndToEnd, ClientExplainsFailures) {
    // Nothing listens on port 1 (tcpmux) on these machines.
    const CommandResult unreachable =
        run(fmt::format("{} render --server ws://127.0.0.1:1 --size 8x8 --out {} --timeout 5",
                        TENSORCAST_CLIENT_BIN, temp_path("none.png")));
    EXPECT_EQ(unreachable.status, 3) << unreachable.output;
    EXPECT_NE(unreachable.output.find("cannot connect"), std::string::npos) << unreachable.output;

    Server server;
    ASSERT_GT(server.port(), 0);
    const CommandResult unknown =
        run(fmt::format("{} render --server {} --dataset nope --size 8x8 --out {}",
                        TENSORCAST_CLIENT_BIN, server.url(), temp_path("n.png")));
    EXPECT_EQ(unknown.status, 4) << unknown.output;
    EXPECT_NE(unknown.output.find("unknown_dataset"), std::string::npos) << unknown.output;

    const CommandResult bad_size = run(fmt::format("{} render --server {} --size 0x8 --out x.png",
                                                   TENSORCAST_CLIENT_BIN, server.url()));
    EXPECT_EQ(bad_size.status, 2) << bad_size.output;
    EXPECT_NE(bad_size.output.find("--size"), std::string::npos);

    const CommandResult help = run(fmt::format("{} render --help", TENSORCAST_CLIENT_BIN));
    EXPECT_EQ(help.status, 0);
    EXPECT_NE(help.output.find("--eye"), std::string::npos);
}

TEST(EndToEnd, ServerCommandLine) {
    const CommandResult help = run(fmt::format("{} serve --help", TENSORCAST_SERVER_BIN));
    EXPECT_EQ(help.status, 0);
    EXPECT_NE(help.output.find("--listen"), std::string::npos);
    EXPECT_NE(help.output.find("--catalog"), std::string::npos);
    const CommandResult bad = run(fmt::format("{} serve --listen nowhere", TENSORCAST_SERVER_BIN));
    EXPECT_EQ(bad.status, 2) << bad.output;
    const std::string cat = temp_path("catalog.json");
    std::ofstream(cat) << R"({"datasets":[{"id":"x","kind":"bogus"}]})";
    const CommandResult bad_cat = run(fmt::format(
        "{} serve --open --listen 127.0.0.1:0 --catalog {}", TENSORCAST_SERVER_BIN, cat));
    EXPECT_EQ(bad_cat.status, 5) << bad_cat.output;
    EXPECT_NE(bad_cat.output.find(cat), std::string::npos) << bad_cat.output;
    std::filesystem::remove(cat);
    const CommandResult none = run(TENSORCAST_SERVER_BIN);
    EXPECT_EQ(none.status, 2);
}

TEST(EndToEnd, TokensFromTheCommandLineAndGracefulShutdown) {
    // Neither tokens nor --open: refused, with what to do.
    const CommandResult none =
        run(fmt::format("{} serve --listen 127.0.0.1:0", TENSORCAST_SERVER_BIN));
    EXPECT_EQ(none.status, 2) << none.output;
    EXPECT_NE(none.output.find("--tokens"), std::string::npos) << none.output;
    // --open only on loopback.
    const CommandResult wide =
        run(fmt::format("{} serve --open --listen 0.0.0.0:0", TENSORCAST_SERVER_BIN));
    EXPECT_EQ(wide.status, 2) << wide.output;
    EXPECT_NE(wide.output.find("loopback"), std::string::npos) << wide.output;
    const CommandResult bad_role = run(fmt::format("{} token x superuser", TENSORCAST_SERVER_BIN));
    EXPECT_EQ(bad_role.status, 2);

    // `token` makes a token and the file entry that holds only its digest.
    const CommandResult made = run(fmt::format("{} token dr-lee viewer", TENSORCAST_SERVER_BIN));
    ASSERT_EQ(made.status, 0) << made.output;
    const auto newline = made.output.find('\n');
    ASSERT_NE(newline, std::string::npos);
    const std::string token = made.output.substr(0, newline);
    const auto entry = nlohmann::json::parse(made.output.substr(newline + 1));
    EXPECT_GE(token.size(), 32u);
    EXPECT_EQ(entry["name"], "dr-lee");
    EXPECT_EQ(entry["role"], "viewer");
    EXPECT_EQ(entry["sha256"].get<std::string>().size(), 64u);
    EXPECT_EQ(entry.dump().find(token), std::string::npos) << "the file must not hold the token";
    const std::string file = temp_path("tokens.json");
    std::ofstream(file) << nlohmann::json{{"tokens", {entry}}}.dump();
    const CommandResult broken_file =
        run(fmt::format("{} serve --tokens /nonexistent/tokens.json", TENSORCAST_SERVER_BIN));
    EXPECT_EQ(broken_file.status, 2) << broken_file.output;

    Server server({"--tokens", file});
    ASSERT_TRUE(server.ready()) << (server.lines().empty() ? "" : server.lines()[0]);
    tc::client::WsClient anonymous;
    ASSERT_TRUE(anonymous.connect({"127.0.0.1", std::to_string(server.port()), "/v1"}, 5s));
    ASSERT_TRUE(anonymous.send_text(R"({"type":"hello","protocol":1})", 5s));
    auto refused = anonymous.read_json(10s);
    ASSERT_TRUE(refused) << refused.error();
    EXPECT_EQ((*refused)["code"], "unauthorized");
    EXPECT_FALSE(anonymous.read(5s));
    EXPECT_EQ(anonymous.close_code(), 4001);

    tc::client::WsClient c;
    ASSERT_TRUE(c.connect({"127.0.0.1", std::to_string(server.port()), "/v1"}, 5s));
    ASSERT_TRUE(c.send_json({{"type", "hello"}, {"protocol", 1}, {"token", token}}, 5s));
    auto w = c.read_json(10s);
    ASSERT_TRUE(w) << w.error();
    EXPECT_EQ((*w)["user"], "dr-lee");
    EXPECT_EQ((*w)["role"], "viewer");
    ASSERT_TRUE(c.send_text(R"({"type":"load","dataset":"phantom"})", 5s));
    auto l = c.read_json(30s);
    ASSERT_TRUE(l) << l.error();
    ASSERT_EQ((*l)["type"], "loaded");
    ASSERT_TRUE(c.send_text(
        R"({"type":"update","seq":1,"scene":{"viewport":{"width":64,"height":64}}})", 5s));
    ASSERT_TRUE(c.send_text(R"({"type":"render","seq":2,"level":"full"})", 5s));
    // SIGTERM: the client hears `shutdown`, gets its frame, and the connection closes (1001).
    std::this_thread::sleep_for(300ms);
    const int status = server.stop();
    bool shutdown_seen = false, frame_seen = false;
    std::string texts;
    while (auto m = c.read(20s)) {
        if (m->binary) {
            frame_seen = true;
            continue;
        }
        texts += m->text() + "\n";
        shutdown_seen = shutdown_seen || nlohmann::json::parse(m->text())["type"] == "shutdown";
    }
    EXPECT_TRUE(shutdown_seen) << texts;
    EXPECT_TRUE(frame_seen) << "the frame in flight is finished before closing; got " << texts;
    EXPECT_EQ(c.close_code(), 1001);
    EXPECT_EQ(status, 0);
    std::filesystem::remove(file);
}

TEST(EndToEnd, SigtermDuringAHugeFrameKeepsTheGracePeriodAndClosesEveryClient) {
    // A 4096x4096 frame at the reference preset took 37 s on llvmpipe and held the shutdown for
    // 15 s (also with --shutdown-grace-s 1), every client getting 1006. Now it is rendered in
    // bands and abandoned at the next band: the grace period holds, everyone gets 1001.
    Server server({"--shutdown-grace-s", "1"});
    ASSERT_TRUE(server.ready());
    const tc::client::Url url{"127.0.0.1", std::to_string(server.port()), "/v1"};
    tc::client::WsClient heavy, other;
    for (auto* c : {&heavy, &other}) {
        ASSERT_TRUE(c->connect(url, 5s));
        ASSERT_TRUE(c->send_text(R"({"type":"hello","protocol":1})", 5s));
        ASSERT_TRUE(c->read_json(10s));
        ASSERT_TRUE(c->send_text(R"({"type":"load","dataset":"phantom"})", 5s));
        ASSERT_TRUE(c->read_json(30s));
    }
    ASSERT_TRUE(heavy.send_text(R"({"type":"update","seq":1,"scene":{"viewport":{"width":4096,)"
                                R"("height":4096},"quality":{"preset":"reference"}}})",
                                5s));
    ASSERT_TRUE(heavy.send_text(R"({"type":"render","seq":2})", 5s));
    std::this_thread::sleep_for(1500ms);  // well into the frame
    const auto t0 = std::chrono::steady_clock::now();
    const int status = server.stop();
    const double exit_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    EXPECT_EQ(status, 0);
    // Not a timed assertion: 1001 below means every connection closed within the grace period
    // (after it they are cut, 1006). The time is printed for the record.
    std::printf("SIGTERM to exit during a 4096x4096 reference frame: %.2f s (grace 1 s)\n", exit_s);
    std::string texts;
    while (auto m = heavy.read(5s)) {
        if (!m->binary)
            texts += m->text() + "\n";
    }
    EXPECT_NE(texts.find("\"shutting_down\""), std::string::npos) << texts;
    EXPECT_EQ(heavy.close_code(), 1001) << texts;
    while (other.read(5s)) {
    }
    EXPECT_EQ(other.close_code(), 1001);
}

TEST(EndToEnd, CatalogueDatasetsAreOffered) {
    const std::string cat = temp_path("catalog_ok.json");
    std::ofstream(cat)
        << R"({"datasets":[{"id":"coarse","title":"Coarse phantom","kind":"phantom","dims":[20,24,18],"spacing_mm":8}]})";
    Server server({"--catalog", cat});
    ASSERT_GT(server.port(), 0);
    const std::string out = temp_path("coarse.png");
    const CommandResult r =
        run(fmt::format("{} render --server {} --dataset coarse --size 32x32 --out {}",
                        TENSORCAST_CLIENT_BIN, server.url(), out));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_TRUE(std::filesystem::exists(out));
    std::filesystem::remove(out);
    std::filesystem::remove(cat);
}

TEST(Fit, FitsSyntheticDwiWrittenAsNifti) {
    // 6 x 5 x 4 voxels, 2 b0 + 30 directions at b = 1000; voxel v has a known prolate tensor.
    const std::string dir = temp_path("fit");
    std::filesystem::create_directories(dir);
    tc::GradientTable t;
    t.bvals = {0.0, 3.0};
    t.bvecs = {glm::dvec3(0), glm::dvec3(0, 0, 1)};
    for (int i = 0; i < 30; ++i) {
        const double z = 1.0 - 2.0 * (i + 0.5) / 30.0, r = std::sqrt(1.0 - z * z);
        t.bvals.push_back(1000.0);
        t.bvecs.push_back({r * std::cos(i * 2.4), r * std::sin(i * 2.4), z});
    }
    std::ofstream bval(dir + "/dwi.bval"), bvec(dir + "/dwi.bvec");
    for (double b : t.bvals)
        bval << b << " ";
    for (int a = 0; a < 3; ++a) {
        for (const auto& g : t.bvecs)
            bvec << g[a] << " ";
        bvec << "\n";
    }
    bval.close();
    bvec.close();
    tc::NiftiVolume dwi;
    dwi.dims = {6, 5, 4, static_cast<std::int64_t>(t.bvals.size())};
    const std::size_t voxels = 120, n = t.bvals.size();
    dwi.data.resize(voxels * n);
    std::vector<tc::Tensor6<double>> truth;
    for (std::size_t v = 0; v < voxels; ++v) {
        const double a = 0.05 * static_cast<double>(v);
        const glm::dvec3 dir1(std::cos(a), std::sin(a), 0.3);
        truth.push_back(tc::prolate_tensor(glm::normalize(dir1), 1.6e-3, 0.35e-3));
        for (std::size_t k = 0; k < n; ++k) {
            const double b = t.bvals[k] < 50 ? 0.0 : t.bvals[k];
            dwi.data[k * voxels + v] = static_cast<float>(
                800.0 * std::exp(-b * glm::dot(t.bvecs[k], truth.back().apply(t.bvecs[k]))));
        }
    }
    ASSERT_TRUE(tc::write_nifti(dir + "/dwi.nii.gz", dwi));
    const CommandResult r = run(fmt::format(
        "{} fit --dwi {d}/dwi.nii.gz --bval {d}/dwi.bval --bvec {d}/dwi.bvec --method wls "
        "--out-tensor {d}/t.nii.gz --out-fa {d}/fa.nii --out-evals {d}/l.nii.gz --out-v1 "
        "{d}/v1.nii.gz",
        TENSORCAST_SERVER_BIN, fmt::arg("d", dir)));
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("fitted 120 voxels (32 volumes, 2 b0) by wls"), std::string::npos)
        << r.output;
    auto tensor = tc::read_nifti(dir + "/t.nii.gz");
    auto fa = tc::read_nifti(dir + "/fa.nii");
    auto v1 = tc::read_nifti(dir + "/v1.nii.gz");
    ASSERT_TRUE(tensor && fa && v1);
    ASSERT_EQ(tensor->dims[3], 6);
    for (std::size_t v = 0; v < voxels; ++v) {
        const auto& d = truth[v];
        const double want[6] = {d.xx, d.xy, d.xz, d.yy, d.yz, d.zz};  // FSL order
        for (int k = 0; k < 6; ++k) {
            ASSERT_NEAR(tensor->data[static_cast<std::size_t>(k) * voxels + v], want[k], 2e-8) << v;
        }
        ASSERT_NEAR(fa->data[v], tc::fractional_anisotropy(d), 1e-5);
        const glm::dvec3 e(v1->data[v], v1->data[voxels + v], v1->data[2 * voxels + v]);
        ASSERT_GT(std::abs(glm::dot(e, tc::eigen_jacobi(d).vectors[0])), 1.0 - 1e-6);
    }
    // Mismatched inputs are refused with a message naming the files.
    const CommandResult bad =
        run(fmt::format("{} fit --dwi {d}/dwi.nii.gz --bval {d}/dwi.bvec "
                        "--bvec {d}/dwi.bvec --out-fa {d}/x.nii",
                        TENSORCAST_SERVER_BIN, fmt::arg("d", dir)));
    EXPECT_EQ(bad.status, 5) << bad.output;
    EXPECT_NE(bad.output.find("dwi.bvec"), std::string::npos) << bad.output;
    std::filesystem::remove_all(dir);
}

TEST(Fit, FitsTheRealPhilipsScan) {
    const std::string data = TENSORCAST_SHARED_DATA_DIR "/philips_dwi";
    if (!std::filesystem::exists(data + "/dwi.nii.gz")) {
        GTEST_SKIP() << data << " is absent (the shared test data is not part of a clone)";
    }
    const std::string dir = temp_path("fitreal");
    std::filesystem::create_directories(dir);
    const CommandResult r = run(
        fmt::format("{} fit --dwi {}/dwi.nii.gz --bval {}/dwi.bval --bvec {}/dwi.bvec --method ols "
                    "--out-fa {d}/fa.nii.gz --out-evals {d}/l.nii.gz",
                    TENSORCAST_SERVER_BIN, data, data, data, fmt::arg("d", dir)));
    ASSERT_EQ(r.status, 0) << r.output;
    std::printf("%s", r.output.c_str());
    auto fa = tc::read_nifti(dir + "/fa.nii.gz");
    ASSERT_TRUE(fa) << fa.error();
    EXPECT_EQ(fa->dims[0], 112);
    EXPECT_EQ(fa->dims[2], 32);
    std::size_t high = 0;
    for (float x : fa->data) {
        ASSERT_TRUE(std::isfinite(x));
        ASSERT_GE(x, 0.0f);
        ASSERT_LE(x, 1.0f);
        high += x > 0.5f;
    }
    // White matter of a 64 mm slab through the corpus callosum: thousands of voxels above 0.5.
    EXPECT_GT(high, 2000u) << high;
    std::filesystem::remove_all(dir);
}

TEST(Fit, AgreesWithMrtrixOnTheRealScan) {
    const std::string data = TENSORCAST_SHARED_DATA_DIR "/philips_dwi";
    if (!std::filesystem::exists(data + "/dwi.nii.gz")) {
        GTEST_SKIP() << data << " is absent (the shared test data is not part of a clone)";
    }
    if (run("command -v dwi2tensor && command -v tensor2metric").status != 0) {
        GTEST_SKIP()
            << "MRtrix3 (Debian package mrtrix3) is not installed: no reference to compare";
    }
    const std::string dir = temp_path("mrtrix");
    std::filesystem::create_directories(dir);
    // MRtrix: plain OLS (-iter 0: no reweighting), tensor in scanner (RAS) space.
    const CommandResult mr = run(fmt::format(
        "dwi2tensor -quiet -force -ols -iter 0 -fslgrad {d}/dwi.bvec {d}/dwi.bval {d}/dwi.nii.gz "
        "{o}/mr_tensor.nii && tensor2metric -quiet -force -fa {o}/mr_fa.nii -vector {o}/mr_v1.nii "
        "-num 1 -modulate none {o}/mr_tensor.nii",
        fmt::arg("d", data), fmt::arg("o", dir)));
    ASSERT_EQ(mr.status, 0) << mr.output;
    const CommandResult ours = run(fmt::format(
        "{} fit --dwi {d}/dwi.nii.gz --bval {d}/dwi.bval --bvec {d}/dwi.bvec --method ols "
        "--out-fa {o}/fa.nii --out-v1 {o}/v1.nii",
        TENSORCAST_SERVER_BIN, fmt::arg("d", data), fmt::arg("o", dir)));
    ASSERT_EQ(ours.status, 0) << ours.output;
    auto fa = tc::read_nifti(dir + "/fa.nii"), mfa = tc::read_nifti(dir + "/mr_fa.nii");
    auto v1 = tc::read_nifti(dir + "/v1.nii"), mv1 = tc::read_nifti(dir + "/mr_v1.nii");
    auto dwi = tc::read_nifti(data + "/dwi.nii.gz");
    ASSERT_TRUE(fa && mfa && v1 && mv1 && dwi);
    const std::size_t n = fa->voxels_per_volume();
    ASSERT_EQ(mfa->voxels_per_volume(), n);
    // Our vectors are in the bvec frame (FSL: voxel axes, x negated when det > 0); MRtrix's
    // in scanner space: v_world = R F v with R the affine's rotation, F = diag(-1, 1, 1) when
    // det(R) > 0.
    glm::dmat3 r(dwi->voxel_to_world);
    for (int c = 0; c < 3; ++c)
        r[c] = glm::normalize(r[c]);
    glm::dmat3 flip(1.0);
    if (glm::determinant(r) > 0)
        flip[0][0] = -1.0;
    const glm::dmat3 to_world = r * flip;
    // White matter: FA >= 0.3 in MRtrix's fit, with a b0 signal well above the background.
    std::vector<double> dfa, angle;
    double b0_max = 0;
    for (std::size_t i = 0; i < n; ++i)
        b0_max = std::max<double>(b0_max, dwi->data[i]);
    for (std::size_t i = 0; i < n; ++i) {
        if (!(mfa->data[i] >= 0.3f && mfa->data[i] <= 1.0f) || dwi->data[i] < 0.05 * b0_max)
            continue;
        dfa.push_back(std::abs(double(fa->data[i]) - double(mfa->data[i])));
        const glm::dvec3 a = glm::normalize(
            to_world * glm::dvec3(v1->data[i], v1->data[n + i], v1->data[2 * n + i]));
        const glm::dvec3 b(mv1->data[i], mv1->data[n + i], mv1->data[2 * n + i]);
        angle.push_back(std::atan2(glm::length(glm::cross(a, b)), std::abs(glm::dot(a, b))) *
                        180.0 / 3.14159265358979);
    }
    ASSERT_GT(dfa.size(), 1000u);
    std::sort(dfa.begin(), dfa.end());
    std::sort(angle.begin(), angle.end());
    const double median_dfa = dfa[dfa.size() / 2];
    const double p99_angle = angle[angle.size() * 99 / 100];
    std::printf(
        "vs MRtrix3 dwi2tensor -ols -iter 0 over %zu white-matter voxels: median |dFA| "
        "%.2e, max |dFA| %.2e, 99th percentile v1 angle %.4f deg\n",
        dfa.size(), median_dfa, dfa.back(), p99_angle);
    // Same model, same data: agreement to float rounding (and MRtrix's b of 0.001-0.004 for
    // the b0 volumes, which we treat as exactly 0).
    EXPECT_LT(median_dfa, 1e-4);
    EXPECT_LT(p99_angle, 0.5);
    std::filesystem::remove_all(dir);
}

TEST(Info, DescribesVolumesAndNamesBrokenOnes) {
    const std::string dir = temp_path("info");
    std::filesystem::create_directories(dir);
    tc::RawVolume v;
    v.header.dims = {4, 3, 2};
    v.header.voxel_to_world = glm::dmat4(glm::dvec4(-2, 0, 0, 0), glm::dvec4(0, 2, 0, 0),
                                         glm::dvec4(0, 0, 5, 0), glm::dvec4(10, -20, 30, 1));
    v.data.assign(24, 7.5f);
    v.data[3] = std::numeric_limits<float>::quiet_NaN();
    tc::NiftiWriteOptions o;
    o.datatype = 16;
    ASSERT_TRUE(tc::write_nifti_volume(dir + "/t1.nii", v, o));
    std::ofstream(dir + "/broken.nii.gz") << "garbage";
    const CommandResult r = run(fmt::format("{} info {d}/t1.nii {d}/broken.nii.gz",
                                            TENSORCAST_SERVER_BIN, fmt::arg("d", dir)));
    std::printf("%s", r.output.c_str());
    EXPECT_EQ(r.status, 5);  // one file could not be read
    for (const char* want :
         {"NIfTI-1 (float32)", "4 x 3 x 2", "2 x 2 x 5 mm", "sform (scanner)", "orientation LAS",
          "scalar volume", "7.5 .. 7.5; 1 NaN/Inf of 24", "broken.nii.gz", "error"}) {
        EXPECT_NE(r.output.find(want), std::string::npos) << want;
    }
    EXPECT_EQ(run(fmt::format("{} info", TENSORCAST_SERVER_BIN)).status, 2);
    std::filesystem::remove_all(dir);
}

TEST(Info, DescribesTheRealScanAndTheColinTemplate) {
    const std::string dwi = TENSORCAST_SHARED_DATA_DIR "/philips_dwi/dwi.nii.gz";
    const std::string colin = "/usr/share/mricron/templates/ch2.nii.gz";
    if (!std::filesystem::exists(dwi) || !std::filesystem::exists(colin)) {
        GTEST_SKIP() << dwi << " or " << colin
                     << " is absent (shared test data; Debian package mricron-data)";
    }
    const CommandResult r = run(fmt::format("{} info {} {}", TENSORCAST_SERVER_BIN, dwi, colin));
    std::printf("%s", r.output.c_str());
    EXPECT_EQ(r.status, 0);
    for (const char* want : {"112 x 112 x 32, 17 components", "raw DWI", "NIfTI-1 (uint8)",
                             "181 x 217 x 181", "sform (MNI-152)", "0 NaN/Inf"}) {
        EXPECT_NE(r.output.find(want), std::string::npos) << want;
    }
}

TEST(EndToEnd, RealScanIsFittedOnLoadAndRendersWithTheColinT1) {
    const std::string data = TENSORCAST_SHARED_DATA_DIR "/philips_dwi";
    const std::string colin = "/usr/share/mricron/templates/ch2.nii.gz";
    if (!std::filesystem::exists(data + "/dwi.nii.gz") || !std::filesystem::exists(colin)) {
        GTEST_SKIP() << data << " or " << colin
                     << " is absent (shared test data; Debian package mricron-data)";
    }
    // One data root holding copies (a symlink out of the root would be refused).
    const std::string root = temp_path("realroot");
    std::filesystem::create_directories(root);
    for (const char* f : {"dwi.nii.gz", "dwi.bval", "dwi.bvec"})
        std::filesystem::copy_file(data + "/" + f, root + "/" + f);
    std::filesystem::copy_file(colin, root + "/ch2.nii.gz");
    const std::string cat = root + "/catalog.json";
    std::ofstream(cat) << R"({"datasets":[{"id":"philips","kind":"files","title":"Philips DWI",
        "dwi":{"file":"dwi.nii.gz","bval":"dwi.bval","bvec":"dwi.bvec"},"mri":"ch2.nii.gz"}]})";
    Server server({"--catalog", cat});
    ASSERT_TRUE(server.ready());
    const std::string out = root + "/philips.png";
    const CommandResult r =
        run(fmt::format("{} render --server {} --dataset philips --size 128x128 --out {}",
                        TENSORCAST_CLIENT_BIN, server.url(), out));
    std::printf("%s", r.output.c_str());
    ASSERT_EQ(r.status, 0) << r.output;
    // The client shows the load's stages (stderr is not a terminal here: one line each).
    EXPECT_NE(r.output.find("loading philips: read tensors"), std::string::npos);
    EXPECT_NE(r.output.find("loading philips: fit"), std::string::npos);
    EXPECT_NE(r.output.find("loading philips: read mri"), std::string::npos);
    EXPECT_NE(r.output.find("loading philips: upload"), std::string::npos);
    std::ifstream in(out, std::ios::binary);
    const std::vector<std::uint8_t> png((std::istreambuf_iterator<char>(in)), {});
    auto img = tc::decode_image(png);
    ASSERT_TRUE(img) << img.error();
    // The default view frames the white matter: a good part of the frame is lit.
    std::size_t lit = 0;
    for (std::size_t i = 0; i < img->rgba.size(); i += 4)
        lit += img->rgba[i] + img->rgba[i + 1] + img->rgba[i + 2] > 30;
    EXPECT_GT(lit, img->rgba.size() / 4 / 20) << lit;
    EXPECT_EQ(server.stop(), 0);
    std::filesystem::remove_all(root);
}

TEST(EndToEnd, CatalogueThatEscapesItsRootIsRefusedAtStart) {
    const std::string root = temp_path("escaperoot");
    std::filesystem::create_directories(root);
    const std::string cat = root + "/catalog.json";
    std::ofstream(cat) << R"({"datasets":[{"id":"x","kind":"files","tensor":"../../etc/passwd"}]})";
    const CommandResult r = run(fmt::format("{} serve --open --listen 127.0.0.1:0 --catalog {}",
                                            TENSORCAST_SERVER_BIN, cat));
    EXPECT_EQ(r.status, 5) << r.output;
    EXPECT_NE(r.output.find(cat), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("\"..\""), std::string::npos) << r.output;
    std::filesystem::remove_all(root);
}

/// Loads `dataset` on a new connection and returns the reply (loaded or error).
nlohmann::json load_on(tc::client::WsClient& c, int port, const std::string& dataset) {
    if (!c.connect({"127.0.0.1", std::to_string(port), "/v1"}, 5s))
        return {};
    if (!c.send_text(R"({"type":"hello","protocol":1,"client":"e2e"})", 5s) || !c.read_json(10s))
        return {};
    if (!c.send_json({{"type", "load"}, {"dataset", dataset}, {"seq", 1}}, 5s))
        return {};
    auto r = c.read_json(60s);
    return r ? *r : nlohmann::json{};
}

TEST(EndToEnd, GpuBudgetEvictsUnusedTexturesAndRefusesBeyondTheInUseOnes) {
    // The phantom (always resident) holds about 21.5 MiB of textures (80x96x72 tensors at
    // 24 B, a 160x192x144 unorm16 MRI); "a" and "b" about 6.8 MiB each (64^3 at 24 B plus a
    // 64^3 unorm16 MRI). A 31 MiB budget holds the phantom and one of them, not both.
    const std::string cat = temp_path("gpu_budget.json");
    std::ofstream(cat) << R"({"datasets":[
        {"id":"a","kind":"phantom","dims":[64,64,64],"spacing_mm":3,"mri_factor":1},
        {"id":"b","kind":"phantom","dims":[64,64,64],"spacing_mm":3,"mri_factor":1}]})";
    Server server({"--catalog", cat, "--gpu-budget-mb", "31", "--keep-unused-s", "600",
                   "--tensor-precision", "fp32"});
    ASSERT_TRUE(server.ready());
    {
        tc::client::WsClient first;
        const auto a = load_on(first, server.port(), "a");
        ASSERT_EQ(a.value("type", ""), "loaded") << a.dump();
        EXPECT_GT(a["memory"]["gpu_bytes"].get<std::uint64_t>(), 6u << 20);
        // "a" is in use: "b" cannot evict it, and the error says so.
        tc::client::WsClient second;
        const auto b = load_on(second, server.port(), "b");
        EXPECT_EQ(b.value("type", ""), "error") << b.dump();
        EXPECT_EQ(b.value("code", ""), "load_failed");
        EXPECT_NE(b.value("message", "").find("GPU memory budget"), std::string::npos) << b.dump();
        first.close();
    }
    // Nobody uses "a" now (kept on the CPU for 600 s): its textures go to make room for "b".
    bool loaded = false;
    for (int attempt = 0; attempt < 50 && !loaded; ++attempt) {
        tc::client::WsClient third;
        const auto b = load_on(third, server.port(), "b");
        loaded = b.value("type", "") == "loaded";
        if (!loaded)
            std::this_thread::sleep_for(100ms);  // the first connection's close is async
    }
    EXPECT_TRUE(loaded);
    EXPECT_EQ(server.stop(), 0);
    std::filesystem::remove(cat);
}

}  // namespace
