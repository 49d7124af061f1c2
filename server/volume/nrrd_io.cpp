// NRRD volumes through Teem's nrrd library: read_nrrd_header, read_nrrd_volume, write_nrrd
// (declared in volume_file.hpp).
//
// Teem conventions this file relies on (checked against Teem 1.12, Debian's libteem2):
//  * Axis order: nrrd->axis[0] is the fastest axis in memory. The component axis of a tensor or
//    vector file is usually axis 0, but nothing requires that; the spatial axes are found by
//    their space directions (or kinds) and the component axis may sit anywhere.
//  * nrrd->axis[a].spaceDirection is the column of the index-to-space matrix for axis a (the
//    "space directions" vector of that axis); nrrd->spaceOrigin is the centre of the first sample.
//  * Measurement frame: the NRRD format spec says each parenthesised vector of the
//    "measurement frame" field is a COLUMN of the matrix that maps measurement-frame (component)
//    coordinates to world-space coordinates. Teem stores nrrd->measurementFrame[i][j] as column
//    i, row j (nrrd.h: "Coeff [i][j] is *column* i & *row* j"), i.e. measurementFrame[i] is the
//    i-th vector as written. That is exactly glm's m[column][row] layout, so it is copied entry
//    for entry and then taken from the file's space to RAS like the space directions.
//  * Data offset: with skipData and keepNrrdDataFileOpen, Teem parses the header, opens the
//    (single) data file, does the "line skip" / "byte skip" (byte skip only for uncompressed
//    encodings) and leaves nio->dataFile open at the first data byte, so ftell() gives where the
//    data starts (for attached data: the header length). We close that FILE ourselves. nrrdLoad
//    closes the header file unless it is that data file.
//  * Errors: Teem reports through biff; biffGetDone(NRRD) hands over a malloc'd text (freed
//    here) and clears the stack. biff and Teem's state are process-wide and not thread-safe, so
//    every sequence of Teem calls here holds one mutex.
//
// Before Teem sees a file, a small text pre-scan of the header refuses sizes below 1 (Teem
// reads "-2" as 0 and blames "size is zero") and checks every detached data file the header
// names (inside ReadLimits::root, existing, a regular file, not standard input), so Teem never
// opens a FIFO, a device or a file outside the data root. The same checks run again on the
// names Teem itself parsed.
//
// Compressed data (gzip, bzip2) are decompressed once into a scratch buffer with zlib / libbz2
// before Teem reads them: Teem 1.12 leaks its decoder state when a stream is truncated or
// corrupt, so it only ever sees whole streams (the cost: a second decompression pass).
//
// write_nrrd: ".nrrd" gives one file with gzip-compressed float32 data; ".nhdr" gives a detached
// header plus a raw "<base>.raw" data file next to it. Other names are refused.

#include <fmt/format.h>
#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <glm/geometric.hpp>

#include <bzlib.h>
#include <teem/nrrd.h>
#include <zlib.h>

#include "volume/volume_file.hpp"

namespace tc {
namespace {

namespace fs = std::filesystem;

std::mutex& teem_mutex() {
    static std::mutex m;
    return m;
}

/// Teem's error text for NRRD, freed and cleared. Teem writes one line per call level, outermost
/// first, each "[nrrd] function: message"; the innermost line says what actually went wrong, so
/// the result is that line without its prefixes, followed by the outer lines that add more than
/// "trouble".
std::string teem_error() {
    char* raw = biffGetDone(NRRD);
    if (raw == nullptr)
        return "Teem gave no reason";
    std::string text(raw);
    std::free(raw);
    std::vector<std::string> lines;
    std::size_t start = 0;
    while (start < text.size()) {
        std::size_t end = text.find('\n', start);
        if (end == std::string::npos)
            end = text.size();
        std::string line = text.substr(start, end - start);
        start = end + 1;
        if (line.rfind("[nrrd] ", 0) == 0)
            line.erase(0, 7);
        // Drop the "functionName: " prefix (function names have no spaces).
        const std::size_t colon = line.find(": ");
        if (colon != std::string::npos && line.find(' ') > colon)
            line.erase(0, colon + 2);
        while (!line.empty() && (line.back() == ' ' || line.back() == ':'))
            line.pop_back();
        // Skip the empty, the "trouble" and the bare "functionName:" levels.
        if (line.empty() || line.find(' ') == std::string::npos ||
            line.rfind("trouble reading", 0) == 0)
            continue;
        lines.push_back(std::move(line));
    }
    if (lines.empty())
        return "Teem gave no reason";
    std::string out = lines.back();
    for (std::size_t i = lines.size() - 1; i-- > 0;) {
        if (lines[i].find("trouble") == std::string::npos)
            out += "; " + lines[i];
    }
    return out;
}

struct NrrdFree {
    void operator()(Nrrd* n) const { nrrdNuke(n); }
};
using NrrdPtr = std::unique_ptr<Nrrd, NrrdFree>;

/// Owns an NrrdIoState and the data FILE Teem may leave open in it (keepNrrdDataFileOpen).
struct IoState {
    NrrdIoState* nio = nrrdIoStateNew();
    bool load_ok = false;
    IoState() = default;
    IoState(const IoState&) = delete;
    IoState& operator=(const IoState&) = delete;
    ~IoState() {
        if (nio == nullptr)
            return;
        // After a failed load nrrdLoad has closed the header file, which may be the same FILE
        // as dataFile: close dataFile only when it is a separate file or the load succeeded.
        if (nio->dataFile != nullptr && (load_ok || nio->dataFile != nio->headerFile))
            std::fclose(nio->dataFile);
        nio->dataFile = nullptr;
        nrrdIoStateNix(nio);
    }
};

const char* type_name(int type) {
    switch (type) {
        case nrrdTypeChar:
            return "int8";
        case nrrdTypeUChar:
            return "uint8";
        case nrrdTypeShort:
            return "int16";
        case nrrdTypeUShort:
            return "uint16";
        case nrrdTypeInt:
            return "int32";
        case nrrdTypeUInt:
            return "uint32";
        case nrrdTypeFloat:
            return "float32";
        case nrrdTypeDouble:
            return "float64";
        default:
            return nullptr;
    }
}

const char* unsupported_type_name(int type) {
    switch (type) {
        case nrrdTypeLLong:
            return "int64";
        case nrrdTypeULLong:
            return "uint64";
        case nrrdTypeBlock:
            return "block";
        default:
            return "unknown";
    }
}

/// Sign flips taking coordinates of a named NRRD space to RAS, how to describe that space, and,
/// for a space that is not anatomical (or not named), what is assumed about it.
struct SpaceToRas {
    glm::dvec3 flip{1.0};
    std::string description;
    std::string assumption;  // empty for the anatomical spaces
};

SpaceToRas space_to_ras(int space) {
    const std::string name =
        space == nrrdSpaceUnknown ? std::string() : std::string(airEnumStr(nrrdSpace, space));
    switch (space) {
        case nrrdSpaceRightAnteriorSuperior:
        case nrrdSpaceRightAnteriorSuperiorTime:
            return {{1, 1, 1}, name, {}};
        case nrrdSpaceLeftAnteriorSuperior:
        case nrrdSpaceLeftAnteriorSuperiorTime:
            return {{-1, 1, 1}, name + " -> RAS", {}};
        case nrrdSpaceLeftPosteriorSuperior:
        case nrrdSpaceLeftPosteriorSuperiorTime:
            return {{-1, -1, 1}, name + " -> RAS", {}};
        // Teem (nrrdEnums.h): scanner-xyz coincides with left-posterior-superior for a patient
        // lying in the usual position.
        case nrrdSpaceScannerXYZ:
        case nrrdSpaceScannerXYZTime:
            return {{-1, -1, 1},
                    name + ", taken as left-posterior-superior -> RAS",
                    "taken as left-posterior-superior (a patient lying head first and supine)"};
        case nrrdSpace3DLeftHanded:
        case nrrdSpace3DLeftHandedTime:
            return {{-1, 1, 1}, name + ", x flipped -> RAS", "x flipped, then taken as RAS"};
        case nrrdSpaceRightDown:
            return {{1, -1, 1}, name + ", y flipped -> RAS", "y flipped, then taken as RAS"};
        case nrrdSpaceRightUp:
        case nrrdSpace3DRightHanded:
        case nrrdSpace3DRightHandedTime:
            return {{1, 1, 1}, name + ", taken as RAS", "taken as RAS"};
        default:
            return {{1, 1, 1}, "unnamed space, taken as RAS", "taken as RAS"};
    }
}

std::string axis_sizes(const Nrrd* n) {
    std::string s;
    for (unsigned a = 0; a < n->dim; ++a) {
        if (a > 0)
            s += 'x';
        s += std::to_string(n->axis[a].size);
    }
    return s;
}

// ----- the text pre-scan and the data-file checks ---------------------------------------------

std::string_view trim(std::string_view s) {
    while (!s.empty() && (s.front() == ' ' || s.front() == '\t'))
        s.remove_prefix(1);
    while (!s.empty() && (s.back() == ' ' || s.back() == '\t' || s.back() == '\r'))
        s.remove_suffix(1);
    return s;
}

std::vector<std::string_view> split_ws(std::string_view s) {
    std::vector<std::string_view> out;
    std::size_t i = 0;
    while (i < s.size()) {
        while (i < s.size() && (s[i] == ' ' || s[i] == '\t'))
            ++i;
        std::size_t j = i;
        while (j < s.size() && s[j] != ' ' && s[j] != '\t')
            ++j;
        if (j > i)
            out.push_back(s.substr(i, j - i));
        i = j;
    }
    return out;
}

/// Expands a "data file: <format> <min> <max> <step>" format with one %d / %0Nd / %Nd / %u.
std::optional<std::string> expand_format(std::string_view format, long long value) {
    const std::size_t pct = format.find('%');
    if (pct == std::string_view::npos)
        return std::nullopt;
    std::size_t i = pct + 1;
    bool zero = false;
    if (i < format.size() && format[i] == '0') {
        zero = true;
        ++i;
    }
    int width = 0;
    while (i < format.size() && format[i] >= '0' && format[i] <= '9' && width < 100)
        width = width * 10 + (format[i++] - '0');
    if (i >= format.size() || (format[i] != 'd' && format[i] != 'u'))
        return std::nullopt;
    if (format.find('%', i + 1) != std::string_view::npos)
        return std::nullopt;
    std::string number = std::to_string(value < 0 ? -value : value);
    const std::size_t need = static_cast<std::size_t>(width) - (value < 0 ? 1 : 0);
    if (width > 0 && number.size() < need)
        number.insert(0, need - number.size(), zero ? '0' : ' ');
    if (value < 0)
        number.insert(0, "-");
    return std::string(format.substr(0, pct)) + number + std::string(format.substr(i + 1));
}

/// The most data files one header may name (a pattern's count is worked out before any name).
constexpr unsigned long long kMaxDataFiles = 65536;

/// The values of a "data file: <format> <min> <max> <step>" pattern, in order: none when `max`
/// is on the wrong side of `min`; an error for a step of 0 or more than kMaxDataFiles values.
/// Counted without overflow for any 64-bit bounds.
std::expected<std::vector<long long>, std::string> pattern_values(long long lo, long long hi,
                                                                  long long step) {
    if (step == 0)
        return std::unexpected(std::string("the data file pattern has a step of 0"));
    using U = unsigned long long;
    const bool up = step > 0;
    if (up ? hi < lo : hi > lo)
        return std::vector<long long>{};
    const U span =
        up ? static_cast<U>(hi) - static_cast<U>(lo) : static_cast<U>(lo) - static_cast<U>(hi);
    const U stride = up ? static_cast<U>(step) : U{0} - static_cast<U>(step);
    const U last = span / stride;  // the count is last + 1
    if (last >= kMaxDataFiles) {
        const std::string count = last == ~U{0} ? "2^64" : std::to_string(last + 1);
        return std::unexpected(
            fmt::format("the data file pattern names {} files (min {}, max {}, step {}); at most "
                        "{} are read",
                        count, lo, hi, step, kMaxDataFiles));
    }
    std::vector<long long> values;
    values.reserve(static_cast<std::size_t>(last + 1));
    for (U k = 0; k <= last; ++k)
        values.push_back(
            static_cast<long long>(static_cast<U>(lo) + (up ? k * stride : U{0} - k * stride)));
    return values;
}

/// Checks one data file named by a detached header (as written; header-relative unless it
/// starts with '/', like Teem). Returns the message (without the path prefix) when refused.
std::optional<std::string> check_data_file(const std::string& name, const fs::path& header_dir,
                                           const ReadLimits& limits) {
    if (name == "-")
        return fmt::format("names standard input (\"-\") as its data file, which is not allowed");
    // The operating system would read the name only up to the NUL: another file than written.
    if (name.find('\0') != std::string::npos)
        return fmt::format("a data file name holds a NUL byte (\"{}\")",
                           name.substr(0, name.find('\0')));
    const fs::path full = !name.empty() && name[0] == '/' ? fs::path(name) : header_dir / name;
    std::error_code ec;
    if (!limits.root.empty()) {
        const fs::path root = fs::weakly_canonical(fs::absolute(limits.root, ec), ec);
        std::error_code ec2;
        const fs::path resolved = fs::weakly_canonical(fs::absolute(full, ec2), ec2);
        bool inside = !ec && !ec2;
        if (inside) {
            const fs::path rel = resolved.lexically_relative(root);
            inside = !rel.empty() && *rel.begin() != ".." && !rel.is_absolute();
        }
        if (!inside)
            return fmt::format("refers to a data file outside the data root: \"{}\" (root \"{}\")",
                               name, limits.root);
    }
    const fs::file_status st = fs::status(full, ec);
    if (ec || !fs::exists(st))
        return fmt::format("data file \"{}\" does not exist (looked for {})", name, full.string());
    if (!fs::is_regular_file(st))
        return fmt::format("data file \"{}\" is not a regular file", name);
    return std::nullopt;
}

/// The data file names a parsed NrrdIoState holds (empty: data attached to the header).
std::expected<std::vector<std::string>, std::string> data_file_names(const NrrdIoState* nio) {
    std::vector<std::string> names;
    if (nio->dataFNFormat != nullptr) {
        auto values = pattern_values(nio->dataFNMin, nio->dataFNMax, nio->dataFNStep);
        if (!values)
            return std::unexpected(values.error());
        for (const long long i : *values) {
            auto name = expand_format(nio->dataFNFormat, i);
            if (!name)
                return std::unexpected(
                    fmt::format("data file pattern \"{}\" is not supported (one %d expected)",
                                nio->dataFNFormat));
            names.push_back(std::move(*name));
        }
    } else {
        if (nio->dataFNArr->len > kMaxDataFiles)
            return std::unexpected(
                fmt::format("the header names {} data files; at most {} are read",
                            nio->dataFNArr->len, kMaxDataFiles));
        for (unsigned i = 0; i < nio->dataFNArr->len; ++i)
            names.emplace_back(nio->dataFN[i]);
    }
    return names;
}

/// Reads the header text (up to the blank line that ends it) and checks what Teem would act on
/// before looking at it: the magic, sizes of at least 1, and the detached data files.
std::optional<std::string> prescan_header(const std::string& path, const ReadLimits& limits) {
    std::ifstream in(path, std::ios::binary);
    if (!in)
        return std::string("cannot open the file");
    std::string line;
    // Lines are read with a bound: a "header" without a blank line, followed by gigabytes of
    // data without a newline, must not become one huge string.
    constexpr std::size_t kMaxLine = std::size_t{1} << 20;
    constexpr std::size_t kMaxNrrdHeaderLine = 768;
    bool too_long = false;
    auto getline = [&in, &too_long](std::istream&, std::string& out) -> std::istream& {
        out.clear();
        for (int ch; (ch = in.get()) != std::char_traits<char>::eof();) {
            if (ch == '\n')
                return in;
            if (out.size() >= kMaxLine) {
                too_long = true;
                in.setstate(std::ios::failbit);
                return in;
            }
            out.push_back(static_cast<char>(ch));
        }
        if (!out.empty())
            in.clear(std::ios::eofbit);  // a last line without a newline still counts
        return in;
    };
    // The whole magic line, NRRD0001-NRRD0005 (what Teem 1.12 reads): on anything else Teem
    // would try its other formats (plain text, PNM, ...), and its text reader leaks on errors.
    if (!getline(in, line) || line.rfind("NRRD000", 0) != 0)
        return std::string("not a NRRD file (it does not start with \"NRRD000\")");
    if (!line.empty() && line.back() == '\r')
        line.pop_back();
    if (line.size() != 8 || line[7] < '1' || line[7] > '5')
        return fmt::format("not a NRRD file: unknown magic \"{}\" (NRRD0001-NRRD0005)", line);
    const fs::path dir = fs::path(path).has_parent_path() ? fs::path(path).parent_path() : ".";
    std::size_t read = line.size();
    bool list = false;  // after "data file: LIST" every further line is a data file name
    std::size_t line_number = 1;
    while (getline(in, line)) {
        ++line_number;
        read += line.size() + 1;
        if (read > (std::size_t{16} << 20))
            return std::string("the header is longer than 16 MiB");
        const std::string_view l = trim(line);
        // Teem 1.12 formats its parse errors into a fixed stack buffer (_biffMsgAddVL, about
        // 1 KB): a longer field it cannot parse overflows it. No real header line is that long
        // (data file lists have a line per file).
        if (!list && l.size() > kMaxNrrdHeaderLine && l[0] != '#')
            return fmt::format("header line {} is {} bytes long; at most {} are read (\"{}...\")",
                               line_number, l.size(), kMaxNrrdHeaderLine, l.substr(0, 40));
        if (list) {
            if (l.empty())
                break;
            if (auto bad = check_data_file(std::string(l), dir, limits))
                return bad;
            continue;
        }
        if (l.empty())
            break;  // end of the header
        if (l[0] == '#')
            continue;
        const std::size_t colon = l.find(':');
        if (colon == std::string_view::npos || l.substr(colon, 3) == ":=")
            continue;
        const std::string_view key = trim(l.substr(0, colon));
        const std::string_view value = trim(l.substr(colon + 1));
        if (key == "sizes") {
            const auto tokens = split_ws(value);
            for (std::size_t a = 0; a < tokens.size(); ++a) {
                long long v = 0;
                const auto [p, ec] =
                    std::from_chars(tokens[a].data(), tokens[a].data() + tokens[a].size(), v);
                if (ec == std::errc() && p == tokens[a].data() + tokens[a].size() && v < 1)
                    return fmt::format(
                        "axis {} has a size of {} in \"sizes: {}\" (every axis needs at least "
                        "one sample)",
                        a, v, value);
            }
        } else if (key == "data file" || key == "datafile") {
            const auto tokens = split_ws(value);
            if (tokens.empty())
                continue;
            if (tokens[0] == "LIST") {
                list = true;
            } else if (tokens.size() >= 4 && tokens[0].find('%') != std::string_view::npos) {
                long long lo = 0, hi = 0, step = 0;
                std::from_chars(tokens[1].data(), tokens[1].data() + tokens[1].size(), lo);
                std::from_chars(tokens[2].data(), tokens[2].data() + tokens[2].size(), hi);
                std::from_chars(tokens[3].data(), tokens[3].data() + tokens[3].size(), step);
                auto values = pattern_values(lo, hi, step);
                if (!values)
                    return values.error();
                for (const long long i : *values) {
                    auto name = expand_format(tokens[0], i);
                    if (!name)
                        return fmt::format(
                            "data file pattern \"{}\" is not supported (one %d expected)",
                            tokens[0]);
                    if (auto bad = check_data_file(*name, dir, limits))
                        return bad;
                }
            } else {
                if (auto bad = check_data_file(std::string(value), dir, limits))
                    return bad;
            }
        }
    }
    if (too_long)
        return std::string("a header line is longer than 1 MiB (no blank line ends the header?)");
    return std::nullopt;
}

// ----- header interpretation -------------------------------------------------------------------

struct DataPiece {
    std::string name;  // as the header names it; empty for data attached to the header
    fs::path file;
    std::uint64_t start = 0;  // first byte of the (possibly compressed) data
};

/// The header plus where its axes sit in the file.
struct Layout {
    VolumeHeader header;
    std::array<unsigned, 3> spatial{0, 0, 0};  // file axis of x, y, z (z unused when 2-D)
    int component_axis = -1;                   // file axis of the components, -1 when none
    // Set by read_layout: the data files (or the file itself) and where their data starts.
    std::vector<DataPiece> pieces;
    std::string encoding;               // Teem's encoding name: "raw", "gzip", "bzip2", ...
    std::uint64_t piece_bytes = 0;      // decoded bytes each piece holds
    std::uint64_t compressed_skip = 0;  // "byte skip" inside a decompressed stream
};

std::expected<Layout, std::string> interpret(const std::string& path, const Nrrd* n,
                                             const ReadLimits& limits) {
    auto fail = [&](const std::string& what) {
        return std::unexpected(fmt::format("{}: {}", path, what));
    };
    Layout out;
    VolumeHeader& h = out.header;
    h.path = path;
    h.format = "NRRD";
    const char* tname = type_name(n->type);
    if (tname == nullptr)
        return fail(fmt::format(
            "values of type {} are not supported (supported: int8, uint8, int16, uint16, int32, "
            "uint32, float32, float64)",
            unsupported_type_name(n->type)));
    h.datatype = tname;

    if (n->dim < 2 || n->dim > 4)
        return fail(
            fmt::format("{} axes ({}); expected 3 spatial axes (or 2 for one slice) and "
                        "at most one component axis",
                        n->dim, axis_sizes(n)));
    for (unsigned a = 0; a < n->dim; ++a) {
        if (n->axis[a].size < 1)
            return fail(
                fmt::format("axis {} has a size of 0 (every axis needs at least one "
                            "sample)",
                            a));
    }

    // Which axes are spatial: with a space, those with a space direction; without one, those
    // whose kind is a domain kind or unknown. A 4-axis file without either says nothing, and
    // then axis 0 is taken as the components (the NRRD habit for vector and tensor data).
    std::vector<unsigned> spatial, other;
    const bool has_space = n->spaceDim > 0;
    for (unsigned a = 0; a < n->dim; ++a) {
        bool is_spatial = false;
        if (has_space)
            is_spatial = airExists(n->axis[a].spaceDirection[0]) != 0;
        else
            is_spatial = n->axis[a].kind == nrrdKindUnknown || nrrdKindIsDomain(n->axis[a].kind);
        (is_spatial ? spatial : other).push_back(a);
    }
    if (!has_space && n->dim == 4 && spatial.size() == 4) {
        bool any_kind = false;
        for (unsigned a = 0; a < n->dim; ++a)
            any_kind = any_kind || n->axis[a].kind != nrrdKindUnknown;
        if (!any_kind) {
            spatial.erase(spatial.begin());
            other.insert(other.begin(), 0u);
        }
    }
    if (has_space && spatial.empty())
        return fail(fmt::format(
            "it has a space ({}) but no axis has a vector in \"space directions\" (missing, or "
            "all \"none\"): its orientation is unknown",
            n->space == nrrdSpaceUnknown
                ? fmt::format("\"space dimension\" {}", n->spaceDim)
                : fmt::format("\"space: {}\"", airEnumStr(nrrdSpace, n->space))));
    if (spatial.size() < 2 || spatial.size() > 3 || other.size() > 1)
        return fail(fmt::format(
            "{} spatial and {} other axes ({}); expected 3 spatial axes (or 2 for one slice) and "
            "at most one component axis{}",
            spatial.size(), other.size(), axis_sizes(n),
            has_space ? " (with a \"space\", the spatial axes are those given a vector in "
                        "\"space directions\")"
                      : ""));

    h.spatial_ndim = static_cast<int>(spatial.size());
    for (std::size_t k = 0; k < spatial.size(); ++k) {
        out.spatial[k] = spatial[k];
        const std::size_t size = n->axis[spatial[k]].size;
        if (size > static_cast<std::size_t>(std::max<std::int64_t>(limits.max_axis, 0)))
            return fail(
                fmt::format("axis {} has {} samples, more than the limit of {} per spatial axis",
                            spatial[k], size, limits.max_axis));
        h.dims[k] = static_cast<std::int64_t>(size);
    }
    if (spatial.size() == 2)
        h.dims[2] = 1;
    if (!other.empty()) {
        out.component_axis = static_cast<int>(other[0]);
        const NrrdAxisInfo& ax = n->axis[other[0]];
        if (ax.size > limits.max_values)
            return fail(fmt::format("the component axis has {} values, more than the limit of {}",
                                    ax.size, limits.max_values));
        h.components = static_cast<std::int64_t>(ax.size);
        if (ax.kind != nrrdKindUnknown)
            h.intent_name = airEnumStr(nrrdKind, ax.kind);
    }

    // Overflow-safe: every factor is at most max_axis / max_values, checked step by step.
    std::uint64_t values = static_cast<std::uint64_t>(h.components);
    for (int k = 0; k < 3; ++k) {
        const auto d = static_cast<std::uint64_t>(h.dims[static_cast<std::size_t>(k)]);
        if (values > limits.max_values / d)
            return fail(fmt::format("header says {} values, more than the limit of {} values",
                                    axis_sizes(n), limits.max_values));
        values *= d;
    }
    if (values > limits.max_values)
        return fail(fmt::format("header says {} values ({}), more than the limit of {} values",
                                axis_sizes(n), values, limits.max_values));
    const std::uint64_t elsize = nrrdElementSize(n);
    if (elsize == 0 || values > std::numeric_limits<std::uint64_t>::max() / elsize)
        return fail("the data size overflows");
    h.data_bytes = values * elsize;

    // Orientation.
    glm::dmat4 m(1.0);
    if (has_space) {
        const SpaceToRas s2r = space_to_ras(n->space);
        const unsigned sdim = std::min(n->spaceDim, 3u);
        auto to_ras = [&](const double* v) {
            glm::dvec3 r(0.0);
            for (unsigned i = 0; i < sdim; ++i)
                r[static_cast<glm::length_t>(i)] = v[i];
            return r * s2r.flip;
        };
        std::array<glm::dvec3, 3> cols{};
        for (std::size_t k = 0; k < spatial.size(); ++k) {
            const double* dir = n->axis[spatial[k]].spaceDirection;
            for (unsigned i = 0; i < sdim; ++i) {
                if (!std::isfinite(dir[i]))
                    return fail(
                        fmt::format("the space direction of axis {} is not finite", spatial[k]));
            }
            cols[k] = to_ras(dir);
            h.voxel_mm[static_cast<glm::length_t>(k)] = glm::length(cols[k]);
        }
        if (spatial.size() == 2) {
            const glm::dvec3 normal = glm::cross(cols[0], cols[1]);
            const double len = glm::length(normal);
            cols[2] = len > 0.0 ? normal / len : glm::dvec3(0, 0, 1);
            h.voxel_mm[2] = 1.0;
        }
        glm::dvec3 origin(0.0);
        bool origin_known = true;
        for (unsigned i = 0; i < sdim; ++i)
            origin_known = origin_known && std::isfinite(n->spaceOrigin[i]);
        if (origin_known)
            origin = to_ras(n->spaceOrigin);
        for (int k = 0; k < 3; ++k)
            m[k] = glm::dvec4(cols[static_cast<std::size_t>(k)], 0.0);
        m[3] = glm::dvec4(origin, 1.0);
        h.transform_source = fmt::format("space directions ({}){}", s2r.description,
                                         origin_known ? "" : ", no space origin");
        if (!s2r.assumption.empty()) {
            h.warnings.push_back(
                n->space == nrrdSpaceUnknown
                    ? fmt::format("{}: \"space dimension\" {} without a named \"space\": its "
                                  "axes are {} (left and right may be swapped)",
                                  path, n->spaceDim, s2r.assumption)
                    : fmt::format("{}: space \"{}\" is not an anatomical space: {} (left and "
                                  "right may be swapped)",
                                  path, airEnumStr(nrrdSpace, n->space), s2r.assumption));
        }
        if (!origin_known) {
            h.warnings.push_back(fmt::format(
                "{}: no \"space origin\": the first voxel is placed at the world origin", path));
        }

        // Measurement frame: copied as stored (see the top of the file), then to RAS:
        // M_ras = diag(flip) * M_file.
        if (sdim == 3) {
            glm::dmat3 mf(1.0);
            bool known = true;
            for (int c = 0; c < 3; ++c) {
                for (int r = 0; r < 3; ++r) {
                    const double v = n->measurementFrame[c][r];
                    known = known && std::isfinite(v);
                    mf[c][r] = v * s2r.flip[r];
                }
            }
            if (known) {
                h.measurement_frame = mf;
            } else if (h.components > 1) {
                // No measurement frame: the NRRD spec puts the components in the coordinates
                // of the space itself, so LPS tensors need the same flip to RAS.
                h.measurement_frame =
                    glm::dmat3(glm::dvec3(s2r.flip[0], 0, 0), glm::dvec3(0, s2r.flip[1], 0),
                               glm::dvec3(0, 0, s2r.flip[2]));
            }
        }
    } else {
        bool any = false;
        for (std::size_t k = 0; k < spatial.size(); ++k) {
            const NrrdAxisInfo& ax = n->axis[spatial[k]];
            double spacing = ax.spacing;
            double first = 0.0;
            const bool minmax = std::isfinite(ax.min) && std::isfinite(ax.max);
            if (minmax) {
                first = nrrdAxisInfoPos(n, spatial[k], 0.0);
                if (!std::isfinite(spacing) && ax.size > 1)
                    spacing = nrrdAxisInfoPos(n, spatial[k], 1.0) - first;
            } else if (std::isfinite(ax.min)) {
                first = ax.min;
            }
            if (!std::isfinite(spacing) || spacing == 0.0)
                spacing = 1.0;
            else
                any = true;
            any = any || std::isfinite(ax.min);
            m[static_cast<glm::length_t>(k)][static_cast<glm::length_t>(k)] = spacing;
            m[3][static_cast<glm::length_t>(k)] = first;
            h.voxel_mm[static_cast<glm::length_t>(k)] = std::abs(spacing);
        }
        h.transform_source = any ? "axis spacings (no space; identity orientation)"
                                 : "none (no space or spacings; unit voxels)";
        h.warnings.push_back(fmt::format(
            "{}: no \"space\" and no \"space directions\": the file has no orientation; placed "
            "by {}, the axes taken as RAS (left and right may be swapped)",
            path, any ? "its axis spacings" : "1 mm voxels (it has no spacings either)"));
    }
    h.voxel_to_world = m;
    bool finite = true;
    for (int c = 0; c < 4; ++c) {
        for (int r = 0; r < 4; ++r)
            finite = finite && std::isfinite(m[c][r]);
    }
    if (!finite || !(std::abs(glm::determinant(glm::dmat3(m))) > 1e-12)) {
        return std::unexpected(fmt::format(
            "{}: the {} is not finite or is singular (a zero or repeated space direction)", path,
            h.transform_source));
    }
    return out;
}

/// Teem header pass (skipData) with all checks; returns the layout. Holds the Teem mutex.
std::expected<Layout, std::string> read_layout(const std::string& path, const ReadLimits& limits) {
    std::error_code ec;
    const fs::file_status st = fs::status(path, ec);
    if (ec || !fs::exists(st))
        return std::unexpected(fmt::format("{}: no such file", path));
    if (!fs::is_regular_file(st))
        return std::unexpected(fmt::format("{}: not a regular file", path));
    if (auto bad = prescan_header(path, limits))
        return std::unexpected(fmt::format("{}: {}", path, *bad));

    std::lock_guard lock(teem_mutex());
    NrrdPtr n(nrrdNew());
    IoState io;
    io.nio->skipData = AIR_TRUE;
    io.nio->keepNrrdDataFileOpen = AIR_TRUE;
    if (nrrdLoad(n.get(), path.c_str(), io.nio) != 0) {
        std::string why = teem_error();
        return std::unexpected(fmt::format("{}: not a readable NRRD header: {}", path, why));
    }
    io.load_ok = true;

    auto layout = interpret(path, n.get(), limits);
    if (!layout)
        return layout;

    // The data files as Teem parsed them (the pre-scan saw the same names; checked again here).
    auto names = data_file_names(io.nio);
    if (!names)
        return std::unexpected(fmt::format("{}: {}", path, names.error()));
    const fs::path dir = fs::path(path).has_parent_path() ? fs::path(path).parent_path() : ".";
    for (const std::string& name : *names) {
        if (auto bad = check_data_file(name, dir, limits))
            return std::unexpected(fmt::format("{}: {}", path, *bad));
    }

    // Where each data piece starts. Teem has done the line skip (and, for uncompressed
    // encodings, the byte skip) on the data file it kept open; for several data files the line
    // skip is repeated here.
    Layout& out = *layout;
    const std::uint64_t bytes = out.header.data_bytes;
    const std::size_t pieces = std::max<std::size_t>(names->size(), 1);
    out.piece_bytes = bytes / pieces;
    out.encoding = io.nio->encoding != nullptr ? io.nio->encoding->name : "";
    const bool compressed = io.nio->encoding != nullptr && io.nio->encoding->isCompression;
    out.compressed_skip =
        compressed && io.nio->byteSkip > 0 ? static_cast<std::uint64_t>(io.nio->byteSkip) : 0;
    const bool raw = io.nio->encoding == nrrdEncodingRaw;
    for (std::size_t i = 0; i < pieces; ++i) {
        DataPiece piece;
        piece.name = names->empty() ? std::string() : (*names)[i];
        piece.file = names->empty()         ? fs::path(path)
                     : piece.name[0] == '/' ? fs::path(piece.name)
                                            : dir / piece.name;
        const std::uintmax_t size = fs::file_size(piece.file, ec);
        if (ec)
            return std::unexpected(
                fmt::format("{}: cannot tell the size of {}", path, piece.file.string()));
        if (pieces == 1 && io.nio->dataFile != nullptr) {
            const long start = std::ftell(io.nio->dataFile);
            if (start < 0)
                return std::unexpected(fmt::format("{}: cannot tell where the data starts", path));
            piece.start = static_cast<std::uint64_t>(start);
        } else {
            std::ifstream in(piece.file, std::ios::binary);
            for (unsigned l = 0; l < io.nio->lineSkip && in; ++l)
                in.ignore(std::numeric_limits<std::streamsize>::max(), '\n');
            const std::streamoff at =
                in ? static_cast<std::streamoff>(in.tellg()) : static_cast<std::streamoff>(size);
            piece.start = static_cast<std::uint64_t>(std::max<std::streamoff>(at, 0));
            if (raw && io.nio->byteSkip == -1)
                piece.start = size >= out.piece_bytes ? size - out.piece_bytes : 0;
            else if (raw && io.nio->byteSkip > 0)
                piece.start += static_cast<std::uint64_t>(io.nio->byteSkip);
        }
        // Uncompressed binary data must fit in its file.
        const std::uint64_t after = size > piece.start ? size - piece.start : 0;
        if (raw && after < out.piece_bytes) {
            const std::string where = names->empty() ? std::string("the file")
                                                     : fmt::format("data file \"{}\"", piece.name);
            const std::string tail = names->empty() ? std::string(" after the header")
                                     : piece.start > 0
                                         ? fmt::format(" after the {} it skips", piece.start)
                                         : std::string();
            const std::string per =
                pieces > 1 ? fmt::format(", {} bytes per data file", out.piece_bytes) : "";
            return std::unexpected(fmt::format(
                "{}: header says {} {} values ({} bytes{}) but {} holds only {} bytes{}", path,
                axis_sizes(n.get()), out.header.datatype, bytes, per, where, after, tail));
        }
        out.pieces.push_back(std::move(piece));
    }
    return layout;
}

/// Decompresses one gzip (or zlib) stream from `start` into a scratch buffer, to check it
/// before Teem reads it: Teem 1.12 leaks its gzip and bzip2 reader state when the data are
/// truncated or corrupt, so Teem only ever sees streams known to be whole. Concatenated gzip
/// members are followed, as Teem does. Returns the problem, if any.
std::optional<std::string> verify_gzip(const fs::path& file, std::uint64_t start,
                                       std::uint64_t need) {
    std::ifstream in(file, std::ios::binary);
    in.seekg(static_cast<std::streamoff>(start));
    if (!in)
        return std::string("cannot read the compressed data");
    z_stream zs{};
    if (inflateInit2(&zs, 15 + 32) != Z_OK)  // 15 + 32: gzip or zlib header, detected
        return std::string("cannot start zlib");
    std::vector<unsigned char> inbuf(1 << 16), outbuf(1 << 16);
    std::uint64_t produced = 0;
    bool ended = false;
    std::optional<std::string> problem;
    auto refill = [&] {
        in.read(reinterpret_cast<char*>(inbuf.data()), static_cast<std::streamsize>(inbuf.size()));
        zs.next_in = inbuf.data();
        zs.avail_in = static_cast<uInt>(in.gcount());
        return zs.avail_in > 0;
    };
    for (;;) {
        if (zs.avail_in == 0 && !refill())
            break;
        zs.next_out = outbuf.data();
        zs.avail_out = static_cast<uInt>(outbuf.size());
        const int ret = inflate(&zs, Z_NO_FLUSH);
        produced += outbuf.size() - zs.avail_out;
        if (ret == Z_STREAM_END) {
            ended = true;
            if (produced >= need)
                break;
            if (zs.avail_in == 0 && !refill())
                break;
            if (zs.avail_in >= 2 && zs.next_in[0] == 0x1f && zs.next_in[1] == 0x8b) {
                inflateReset(&zs);  // another gzip member follows
                ended = false;
                continue;
            }
            break;
        }
        if (ret != Z_OK && ret != Z_BUF_ERROR) {
            problem = fmt::format("zlib: {}", zs.msg != nullptr ? zs.msg : zError(ret));
            break;
        }
    }
    inflateEnd(&zs);
    if (problem)
        return problem;
    if (produced < need)
        return fmt::format("it decompresses to {} bytes, the header needs {}", produced, need);
    if (!ended)
        return fmt::format("the compressed stream stops before its end ({} bytes decompressed)",
                           produced);
    return std::nullopt;
}

/// The same for bzip2 streams.
std::optional<std::string> verify_bzip2(const fs::path& file, std::uint64_t start,
                                        std::uint64_t need) {
    std::ifstream in(file, std::ios::binary);
    in.seekg(static_cast<std::streamoff>(start));
    if (!in)
        return std::string("cannot read the compressed data");
    bz_stream bs{};
    if (BZ2_bzDecompressInit(&bs, 0, 0) != BZ_OK)
        return std::string("cannot start bzip2");
    std::vector<char> inbuf(1 << 16), outbuf(1 << 16);
    std::uint64_t produced = 0;
    bool ended = false;
    std::optional<std::string> problem;
    for (;;) {
        if (bs.avail_in == 0) {
            in.read(inbuf.data(), static_cast<std::streamsize>(inbuf.size()));
            bs.next_in = inbuf.data();
            bs.avail_in = static_cast<unsigned>(in.gcount());
            if (bs.avail_in == 0)
                break;
        }
        bs.next_out = outbuf.data();
        bs.avail_out = static_cast<unsigned>(outbuf.size());
        const int ret = BZ2_bzDecompress(&bs);
        produced += outbuf.size() - bs.avail_out;
        if (ret == BZ_STREAM_END) {
            ended = true;
            break;
        }
        if (ret != BZ_OK) {
            problem = ret == BZ_DATA_ERROR_MAGIC ? std::string("not a bzip2 stream")
                      : ret == BZ_DATA_ERROR     ? std::string("bzip2: corrupt data")
                                                 : fmt::format("bzip2 error {}", ret);
            break;
        }
    }
    BZ2_bzDecompressEnd(&bs);
    if (problem)
        return problem;
    if (produced < need)
        return fmt::format("it decompresses to {} bytes, the header needs {}", produced, need);
    if (!ended)
        return fmt::format("the compressed stream stops before its end ({} bytes decompressed)",
                           produced);
    return std::nullopt;
}

template <class T>
void convert(const void* src, const Layout& layout, const Nrrd* n, float* out) {
    const T* p = static_cast<const T*>(src);
    std::array<std::size_t, NRRD_DIM_MAX> stride{};
    std::size_t s = 1;
    for (unsigned a = 0; a < n->dim; ++a) {
        stride[a] = s;
        s *= n->axis[a].size;
    }
    const VolumeHeader& h = layout.header;
    const auto nx = static_cast<std::size_t>(h.dims[0]);
    const auto ny = static_cast<std::size_t>(h.dims[1]);
    const auto nz = static_cast<std::size_t>(h.dims[2]);
    const auto nc = static_cast<std::size_t>(h.components);
    const std::size_t voxels = nx * ny * nz;
    const std::size_t sx = stride[layout.spatial[0]];
    const std::size_t sy = stride[layout.spatial[1]];
    const std::size_t sz = h.spatial_ndim == 3 ? stride[layout.spatial[2]] : 0;
    const std::size_t sc =
        layout.component_axis >= 0 ? stride[static_cast<std::size_t>(layout.component_axis)] : 0;
    for (std::size_t c = 0; c < nc; ++c) {
        float* dst = out + c * voxels;
        for (std::size_t z = 0; z < nz; ++z) {
            for (std::size_t y = 0; y < ny; ++y) {
                const std::size_t base = c * sc + z * sz + y * sy;
                for (std::size_t x = 0; x < nx; ++x)
                    *dst++ = static_cast<float>(p[base + x * sx]);
            }
        }
    }
}

}  // namespace

std::expected<VolumeHeader, std::string> read_nrrd_header(const std::string& path,
                                                          const ReadLimits& limits) {
    auto layout = read_layout(path, limits);
    if (!layout)
        return std::unexpected(layout.error());
    return std::move(layout->header);
}

std::expected<RawVolume, std::string> read_nrrd_volume(const std::string& path,
                                                       const ReadLimits& limits) {
    auto checked = read_layout(path, limits);
    if (!checked)
        return std::unexpected(checked.error());

    // Compressed data are checked first (see verify_gzip).
    for (const DataPiece& piece : checked->pieces) {
        const std::uint64_t need = checked->piece_bytes + checked->compressed_skip;
        std::optional<std::string> bad;
        if (checked->encoding == "gzip")
            bad = verify_gzip(piece.file, piece.start, need);
        else if (checked->encoding == "bzip2")
            bad = verify_bzip2(piece.file, piece.start, need);
        if (bad) {
            const std::string where =
                piece.name.empty() ? std::string() : fmt::format(" in \"{}\"", piece.name);
            return std::unexpected(
                fmt::format("{}: the {}-compressed data{} is truncated or corrupt: {}", path,
                            checked->encoding, where, *bad));
        }
    }

    std::lock_guard lock(teem_mutex());
    NrrdPtr n(nrrdNew());
    IoState io;
    if (nrrdLoad(n.get(), path.c_str(), io.nio) != 0) {
        const std::string why = teem_error();
        if (io.nio->encoding != nullptr && io.nio->encoding->isCompression)
            return std::unexpected(
                fmt::format("{}: the {}-compressed data is truncated or corrupt: {}", path,
                            io.nio->encoding->name, why));
        return std::unexpected(fmt::format("{}: cannot read the data: {}", path, why));
    }
    io.load_ok = true;
    // The file was read twice: make sure it still says what was checked.
    auto layout = interpret(path, n.get(), limits);
    if (!layout)
        return std::unexpected(layout.error());
    const VolumeHeader& h = layout->header;
    if (h.dims != checked->header.dims || h.components != checked->header.components ||
        h.datatype != checked->header.datatype || n->data == nullptr)
        return std::unexpected(fmt::format("{}: the file changed while it was read", path));

    RawVolume out;
    out.header = h;
    out.data.resize(h.voxels() * static_cast<std::uint64_t>(h.components));
    switch (n->type) {
        case nrrdTypeChar:
            convert<signed char>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeUChar:
            convert<unsigned char>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeShort:
            convert<short>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeUShort:
            convert<unsigned short>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeInt:
            convert<int>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeUInt:
            convert<unsigned int>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeFloat:
            convert<float>(n->data, *layout, n.get(), out.data.data());
            break;
        case nrrdTypeDouble:
            convert<double>(n->data, *layout, n.get(), out.data.data());
            break;
        default:
            return std::unexpected(fmt::format("{}: unsupported value type", path));
    }
    return out;
}

std::expected<void, std::string> write_nrrd(const std::string& path, const RawVolume& volume) {
    auto fail = [&](const std::string& what) {
        return std::unexpected(fmt::format("{}: {}", path, what));
    };
    const auto ends_with = [&](std::string_view suffix) {
        return path.size() >= suffix.size() &&
               path.compare(path.size() - suffix.size(), suffix.size(), suffix) == 0;
    };
    const bool detached = ends_with(".nhdr");
    if (!detached && !ends_with(".nrrd"))
        return fail("write_nrrd needs a name ending in .nrrd or .nhdr");
    const VolumeHeader& h = volume.header;
    for (int k = 0; k < 3; ++k) {
        if (h.dims[static_cast<std::size_t>(k)] < 1)
            return fail(fmt::format("dimension {} is {}", k, h.dims[static_cast<std::size_t>(k)]));
    }
    if (h.components < 1)
        return fail(fmt::format("{} components", h.components));
    const std::uint64_t voxels = h.voxels();
    const auto nc = static_cast<std::uint64_t>(h.components);
    if (volume.data.size() != voxels * nc)
        return fail(
            fmt::format("the volume holds {} values but {}x{}x{} voxels x {} components "
                        "need {}",
                        volume.data.size(), h.dims[0], h.dims[1], h.dims[2], nc, voxels * nc));
    for (int c = 0; c < 4; ++c) {
        for (int r = 0; r < 4; ++r) {
            if (!std::isfinite(h.voxel_to_world[c][r]))
                return fail("voxel_to_world is not finite");
        }
    }

    // Component-major in memory -> components fastest in the file.
    std::vector<float> buf(volume.data.size());
    for (std::uint64_t c = 0; c < nc; ++c) {
        for (std::uint64_t i = 0; i < voxels; ++i)
            buf[i * nc + c] = volume.data[c * voxels + i];
    }

    std::lock_guard lock(teem_mutex());
    struct Nix {
        void operator()(Nrrd* n) const { nrrdNix(n); }  // leaves our buffer alone
    };
    std::unique_ptr<Nrrd, Nix> n(nrrdNew());
    const bool has_components = nc > 1;
    const unsigned dim = has_components ? 4 : 3;
    std::array<std::size_t, NRRD_DIM_MAX> sizes{};
    std::array<int, NRRD_DIM_MAX> kinds{};
    double dirs[NRRD_DIM_MAX][NRRD_SPACE_DIM_MAX];
    for (auto& d : dirs)
        std::fill(std::begin(d), std::end(d), AIR_NAN);
    unsigned a = 0;
    if (has_components) {
        sizes[0] = static_cast<std::size_t>(nc);
        kinds[0] = nc == 7 ? nrrdKind3DMaskedSymMatrix : nrrdKindList;
        a = 1;
    }
    for (int k = 0; k < 3; ++k, ++a) {
        sizes[a] = static_cast<std::size_t>(h.dims[static_cast<std::size_t>(k)]);
        kinds[a] = nrrdKindSpace;
        for (int i = 0; i < 3; ++i)
            dirs[a][i] = h.voxel_to_world[k][i];
    }
    if (nrrdWrap_nva(n.get(), buf.data(), nrrdTypeFloat, dim, sizes.data()) != 0) {
        const std::string why = teem_error();
        return fail(fmt::format("cannot describe the volume to Teem: {}", why));
    }
    nrrdAxisInfoSet_nva(n.get(), nrrdAxisInfoKind, kinds.data());
    // The space first: it sets spaceDim, which says how much of each direction is copied.
    double origin[NRRD_SPACE_DIM_MAX];
    std::fill(std::begin(origin), std::end(origin), AIR_NAN);
    for (int i = 0; i < 3; ++i)
        origin[i] = h.voxel_to_world[3][i];
    if (nrrdSpaceSet(n.get(), nrrdSpaceRightAnteriorSuperior) != 0 ||
        nrrdSpaceOriginSet(n.get(), origin) != 0) {
        const std::string why = teem_error();
        return fail(fmt::format("cannot set the space: {}", why));
    }
    nrrdAxisInfoSet_nva(n.get(), nrrdAxisInfoSpaceDirection, dirs);
    if (h.measurement_frame) {
        // Teem: measurementFrame[column][row], the same order as glm.
        for (int c = 0; c < 3; ++c) {
            for (int r = 0; r < 3; ++r)
                n->measurementFrame[c][r] = (*h.measurement_frame)[c][r];
        }
    }

    IoState io;
    io.nio->encoding = detached ? nrrdEncodingRaw : nrrdEncodingGzip;
    if (!io.nio->encoding->available())
        io.nio->encoding = nrrdEncodingRaw;
    if (nrrdSave(path.c_str(), n.get(), io.nio) != 0) {
        const std::string why = teem_error();
        return fail(fmt::format("cannot write: {}", why));
    }
    return {};
}

}  // namespace tc
