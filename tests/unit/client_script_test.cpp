// tensorcast script's file format and expectation checks (client_cli/script.hpp).
#include <gtest/gtest.h>

#include <fstream>
#include <sstream>

#include "script.hpp"

namespace {

using nlohmann::json;
using tc::cli::parse_script;
using tc::cli::StepKind;

TEST(ClientScript, ParsesStepsWithTheirLinesAndSkipsCommentsAndBlankLines) {
    auto s = parse_script(
        "# a comment\n"
        "\n"
        "{\"step\":\"load\",\"dataset\":\"phantom\"}\n"
        "   # indented comment\r\n"
        "{\"step\":\"update\",\"scene\":{\"viewport\":{\"width\":64}}}\r\n"
        "{\"step\":\"render\",\"level\":\"full\",\"save\":\"a.png\",\"name\":\"first\"}\n"
        "{\"step\":\"expect\",\"frame\":{\"width\":64,\"state_seq\":\"latest\"}}\n"
        "{\"step\":\"expect\",\"reference\":{\"frame\":\"first\",\"psnr_min\":40}}\n");
    ASSERT_TRUE(s) << s.error();
    ASSERT_EQ(s->size(), 5u);
    EXPECT_EQ((*s)[0].kind, StepKind::load);
    EXPECT_EQ((*s)[0].line, 3);
    EXPECT_EQ((*s)[1].kind, StepKind::update);
    EXPECT_EQ((*s)[1].line, 5);
    EXPECT_EQ((*s)[2].line, 6);
    EXPECT_EQ((*s)[2].summary(), "render level full \"first\"");
    EXPECT_EQ((*s)[0].summary(), "load phantom");
    EXPECT_EQ((*s)[4].kind, StepKind::expect);
    EXPECT_EQ((*s)[4].source,
              "{\"step\":\"expect\",\"reference\":{\"frame\":\"first\",\"psnr_min\":40}}");
}

struct BadCase {
    const char* text;
    const char* says;  // a part of the error
};

TEST(ClientScript, ErrorsNameTheLineAndWhatToFix) {
    const BadCase cases[] = {
        {"{\"step\":\"load\"", "line 1: not a JSON object"},
        {"[1,2]", "line 1: a step must be a JSON object"},
        {"{\"dataset\":\"x\"}", "needs \"step\""},
        {"{\"step\":\"fly\"}", "unknown step \"fly\""},
        {"{\"step\":\"load\"}", "\"dataset\" is required"},
        {"{\"step\":\"load\",\"dataset\":\"p\",\"datset\":1}", "unknown member \"datset\""},
        {"{\"step\":\"update\",\"scene\":3}", "scene: must be an object"},
        {"{\"step\":\"render\",\"level\":\"best\"}", "\"best\" is not one of"},
        {"{\"step\":\"render\",\"save\":\"a.bmp\"}", ".png, .jpg, .tif or .exr"},
        {"{\"step\":\"render\",\"quality\":101}", "not in [1, 100]"},
        {"{\"step\":\"wait\"}", "either \"ms\""},
        {"{\"step\":\"wait\",\"ms\":5,\"frame\":{}}", "either \"ms\""},
        {"{\"step\":\"wait\",\"frame\":{\"colour\":1}}", "unknown member \"colour\""},
        {"{\"step\":\"expect\"}", "expects nothing"},
        {"{\"step\":\"expect\",\"frame\":{\"level\":\"hi\"}}", "\"hi\" is not one of"},
        {"{\"step\":\"expect\",\"frame\":{\"state_seq\":\"newest\"}}", "\"latest\""},
        {"{\"step\":\"expect\",\"image\":{\"mean\":[5,1]}}", "range [low, high]"},
        {"{\"step\":\"expect\",\"image\":{\"mean_rgb\":[[0,1]]}}", "three ranges"},
        {"{\"step\":\"expect\",\"error\":\"bad_feild\"}", "not an error code"},
        {"{\"step\":\"expect\",\"reference\":{\"max_abs_diff\":3}}",
         "either \"file\" or \"frame\""},
        {"{\"step\":\"expect\",\"reference\":{\"frame\":\"nope\"}}", "names no earlier"},
        {"{\"step\":\"render\",\"name\":\"a\"}\n{\"step\":\"render\",\"name\":\"a\"}",
         "line 2: the name \"a\" is used twice"},
        {"# only a comment\n", "no steps"},
    };
    for (const auto& c : cases) {
        auto s = parse_script(c.text);
        ASSERT_FALSE(s) << c.text;
        EXPECT_NE(s.error().find(c.says), std::string::npos) << c.text << " -> " << s.error();
    }
}

TEST(ClientScript, TheShippedExampleParses) {
    std::ifstream in(TENSORCAST_SOURCE_DIR "/client_cli/examples/phantom.jsonl");
    ASSERT_TRUE(in);
    std::stringstream text;
    text << in.rdbuf();
    auto s = parse_script(text.str());
    ASSERT_TRUE(s) << s.error();
    EXPECT_GT(s->size(), 10u);
}

tc::protocol::FrameHeader header() {
    tc::protocol::FrameHeader h;
    h.width = 160;
    h.height = 120;
    h.encoding = tc::protocol::Encoding::jpeg;
    h.lossless = false;
    h.subsampled = true;
    h.streamed = true;
    h.level = tc::protocol::Level::interactive;
    h.state_seq = 7;
    return h;
}

TEST(ClientScript, FrameExpectationsReportExpectedAndActual) {
    const auto h = header();
    EXPECT_TRUE(tc::cli::check_frame(json{{"width", 160},
                                          {"height", 120},
                                          {"encoding", "jpg"},
                                          {"level", "interactive"},
                                          {"lossless", false},
                                          {"subsampled", true},
                                          {"streamed", true},
                                          {"state_seq", "latest"}},
                                     h, 7)
                    .empty());
    auto m = tc::cli::check_frame(json{{"width", 128}, {"level", "full"}, {"state_seq", "latest"}},
                                  h, 9);
    ASSERT_EQ(m.size(), 3u);
    EXPECT_EQ(m[0].what, "frame.width");
    EXPECT_EQ(m[0].expected, "128");
    EXPECT_EQ(m[0].actual, "160");
    EXPECT_EQ(m[1].expected, "full");
    EXPECT_EQ(m[1].actual, "interactive");
    EXPECT_EQ(m[2].what, "frame.state_seq");
    EXPECT_EQ(m[2].expected, "9 (the latest update)");
    EXPECT_EQ(m[2].actual, "7");
    EXPECT_FALSE(tc::cli::frame_matches(json{{"state_seq", 6}}, h, 7));
    EXPECT_TRUE(tc::cli::frame_matches(json::object(), h, 7));
}

TEST(ClientScript, ImageAndDifferenceExpectations) {
    tc::cli::ImageStats s;
    s.mean = 10.0;
    s.lit = 0.12;
    s.mean_rgb = {20.0, 5.0, 5.0};
    EXPECT_TRUE(tc::cli::check_image(json::parse(R"({"mean":[5,20],"lit":[0.1,0.2],
        "mean_rgb":[[10,30],[0,10],[0,10]]})"),
                                     s)
                    .empty());
    auto m = tc::cli::check_image(
        json::parse(R"({"mean":[11,20],"mean_rgb":[[0,10],[0,10],[0,10]]})"), s);
    ASSERT_EQ(m.size(), 2u);
    EXPECT_EQ(m[0].what, "image.mean");
    EXPECT_EQ(m[0].expected, "in [11, 20]");
    EXPECT_EQ(m[0].actual, "10");
    EXPECT_EQ(m[1].what, "image.mean_rgb[0] (red)");

    tc::cli::ImageDiff d;
    d.max_abs = 3;
    d.psnr = 41.0;
    EXPECT_EQ(tc::cli::check_diff(json::object(), d).size(), 1u) << "no tolerance: identical";
    EXPECT_TRUE(tc::cli::check_diff(json{{"max_abs_diff", 3}}, d).empty());
    EXPECT_TRUE(tc::cli::check_diff(json{{"psnr_min", 40}}, d).empty());
    auto p = tc::cli::check_diff(json{{"psnr_min", 45}, {"max_abs_diff", 2}}, d);
    ASSERT_EQ(p.size(), 2u);
    EXPECT_EQ(p[1].expected, ">= 45 dB");
}

TEST(ClientScript, ErrorAndReplyExpectations) {
    const json err = json::parse(
        R"({"type":"error","code":"bad_field","message":"scene.viewport.width: must be an integer","field":"scene.viewport.width","seq":3})");
    EXPECT_TRUE(tc::cli::check_error("bad_field", err).empty());
    EXPECT_TRUE(tc::cli::check_error(json{{"code", "bad_field"},
                                          {"field", "scene.viewport.width"},
                                          {"message_contains", "integer"}},
                                     err)
                    .empty());
    EXPECT_EQ(tc::cli::check_error("stale_seq", err).size(), 1u);
    EXPECT_EQ(tc::cli::check_error(json{{"field", "scene.x"}}, err).size(), 1u);
    EXPECT_EQ(tc::cli::check_error("bad_field", nullptr)[0].actual, "no error");
    EXPECT_TRUE(tc::cli::check_error(nullptr, nullptr).empty());
    EXPECT_EQ(tc::cli::check_error(nullptr, err).size(), 1u);

    const json loaded = json::parse(R"({"type":"loaded","dataset":"phantom","dims":[80,96,72],
        "spacing_mm":[2.0,2.0,2.0],"bounds":{"min":[-80,-96,-72]}})");
    EXPECT_TRUE(tc::cli::check_subset(json::parse(R"({"dataset":"phantom","spacing_mm":[2,2,2],
        "bounds":{"min":[-80,-96,-72]}})"),
                                      loaded)
                    .empty());
    auto m = tc::cli::check_subset(json::parse(R"({"dataset":"x","dims":[1,2,3],"mri":{}})"),
                                   loaded, "reply");
    ASSERT_EQ(m.size(), 3u);
    EXPECT_EQ(m[0].what, "reply.dataset");
    EXPECT_EQ(m[0].actual, "phantom");
    EXPECT_EQ(m[2].what, "reply.mri");
    EXPECT_EQ(m[2].actual, "(absent)");
}

}  // namespace
