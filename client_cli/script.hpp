#pragma once
// `tensorcast script`: the file format and the checks of expectations (pure: no I/O; the
// runner is cmd_script.cpp).
//
// A script is JSON Lines: one step per line, a JSON object whose "step" names it; blank lines
// and lines starting with # are ignored. Steps: load, update, render, stream, wait, expect
// (see script_format_help() and docs/client.md, "script").

#include <cstdint>
#include <expected>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "frame_output.hpp"
#include "tensorcast/protocol/frame.hpp"

namespace tc::cli {

enum class StepKind { load, update, render, stream, wait, expect };
std::string_view to_string(StepKind k);

struct Step {
    StepKind kind = StepKind::expect;
    int line = 0;         // 1-based line in the file
    std::string source;   // the line as written
    nlohmann::json spec;  // the object (validated)
    /// One line saying what the step does ("render level full, save a.png").
    std::string summary() const;
};

/// Parses and validates a whole script; errors name the line and what to fix.
std::expected<std::vector<Step>, std::string> parse_script(std::string_view text);

/// The format, briefly (for script --help).
std::string script_format_help();

/// One failed check: what was looked at, what the script wanted, what came.
struct Mismatch {
    std::string what;
    std::string expected;
    std::string actual;
};

/// Checks a frame header against an expectation object {"width", "height", "encoding",
/// "level", "lossless", "subsampled", "streamed", "state_seq"}; `latest_seq` is what
/// "state_seq": "latest" means (the seq of the last update sent).
std::vector<Mismatch> check_frame(const nlohmann::json& expect, const protocol::FrameHeader& h,
                                  std::uint64_t latest_seq);
/// Whether a frame matches (check_frame finds nothing).
bool frame_matches(const nlohmann::json& expect, const protocol::FrameHeader& h,
                   std::uint64_t latest_seq);
/// Checks image statistics against {"mean": [lo, hi], "lit": [lo, hi], "mean_rgb": [[lo, hi] x3]}.
std::vector<Mismatch> check_image(const nlohmann::json& expect, const ImageStats& s);
/// Checks a difference against {"max_abs_diff": N, "psnr_min": dB}.
std::vector<Mismatch> check_diff(const nlohmann::json& expect, const ImageDiff& d);
/// Every member of `expected` must be in `actual` with an equal value (objects recursively;
/// arrays and other values compared whole). `path` prefixes the names in mismatches.
std::vector<Mismatch> check_subset(const nlohmann::json& expected, const nlohmann::json& actual,
                                   const std::string& path = "");
/// Checks an error reply (or its absence: `error` null) against the expectation: a code
/// string, or {"code", "field", "message_contains"}.
std::vector<Mismatch> check_error(const nlohmann::json& expect, const nlohmann::json& error);

}  // namespace tc::cli
