#include "raycast/shader_source.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cctype>
#include <regex>
#include <set>

namespace tc {
namespace {

std::vector<std::string_view> split_lines(std::string_view text) {
    std::vector<std::string_view> lines;
    size_t start = 0;
    while (start <= text.size()) {
        const size_t end = text.find('\n', start);
        if (end == std::string_view::npos) {
            if (start < text.size())
                lines.push_back(text.substr(start));
            break;
        }
        lines.push_back(text.substr(start, end - start));
        start = end + 1;
    }
    return lines;
}

std::string_view trim(std::string_view s) {
    const auto b = s.find_first_not_of(" \t\r");
    if (b == std::string_view::npos)
        return {};
    const auto e = s.find_last_not_of(" \t\r");
    return s.substr(b, e - b + 1);
}

/// Matches `#include "name"` (whitespace allowed after '#'); returns the name or an error.
bool parse_include(std::string_view line, std::string_view& name, bool& malformed) {
    std::string_view t = trim(line);
    malformed = false;
    if (t.empty() || t.front() != '#')
        return false;
    t = trim(t.substr(1));
    if (!t.starts_with("include"))
        return false;
    t = trim(t.substr(7));
    if (t.size() < 2 || t.front() != '"' || t.find('"', 1) != t.size() - 1) {
        malformed = true;
        return true;
    }
    name = t.substr(1, t.size() - 2);
    return true;
}

bool is_version(std::string_view line) {
    std::string_view t = trim(line);
    if (t.empty() || t.front() != '#')
        return false;
    return trim(t.substr(1)).starts_with("version");
}

struct Assembler {
    const ShaderLibrary& lib;
    AssembledShader out;
    std::set<std::string, std::less<>> done;
    std::vector<std::string> stack;

    void emit(std::string_view text, std::string file, int line) {
        out.source.append(text);
        out.source.push_back('\n');
        out.line_map.push_back({std::move(file), line});
    }

    std::expected<void, std::string> include(const ShaderFile& f, bool top) {
        stack.emplace_back(f.name);
        done.emplace(f.name);
        const auto lines = split_lines(f.source);
        for (size_t i = 0; i < lines.size(); ++i) {
            const int lineno = static_cast<int>(i) + 1;
            std::string_view name;
            bool malformed = false;
            if (is_version(lines[i])) {
                if (!top) {
                    return std::unexpected(fmt::format(
                        "{}:{}: #version is only allowed in the top-level shader", f.name, lineno));
                }
                continue;  // emitted by assemble_shader
            }
            if (parse_include(lines[i], name, malformed)) {
                if (malformed) {
                    return std::unexpected(
                        fmt::format("{}:{}: malformed #include, expected #include \"name.glsl\"",
                                    f.name, lineno));
                }
                if (std::find(stack.begin(), stack.end(), name) != stack.end()) {
                    std::string chain;
                    for (const auto& s : stack)
                        chain += s + " -> ";
                    return std::unexpected(
                        fmt::format("{}:{}: include cycle: {}{}", f.name, lineno, chain, name));
                }
                if (done.contains(name)) {
                    emit(fmt::format("// (already included: {})", name), std::string(f.name),
                         lineno);
                    continue;
                }
                const ShaderFile* inc = lib.find(name);
                if (!inc) {
                    return std::unexpected(fmt::format("{}:{}: cannot find included file \"{}\"",
                                                       f.name, lineno, name));
                }
                if (auto r = include(*inc, false); !r)
                    return r;
                continue;
            }
            emit(lines[i], std::string(f.name), lineno);
        }
        stack.pop_back();
        return {};
    }
};

}  // namespace

const ShaderLibrary& ShaderLibrary::embedded() {
    static const ShaderLibrary lib(embedded_shader_files());
    return lib;
}

const ShaderFile* ShaderLibrary::find(std::string_view name) const {
    for (const auto& f : files_) {
        if (f.name == name)
            return &f;
    }
    return nullptr;
}

SourceLocation AssembledShader::locate(int line) const {
    if (line < 1 || static_cast<size_t>(line) > line_map.size())
        return {"?", line};
    return line_map[static_cast<size_t>(line) - 1];
}

std::string AssembledShader::map_log(std::string_view log) const {
    // Mesa: "0:12(5): error: ..."; NVIDIA: "0(12) : error ..."; others: "ERROR: 0:12: ...".
    static const std::regex mesa(R"(^(\s*)(\d+):(\d+)\((\d+)\):\s*(.*)$)");
    static const std::regex nvidia(R"(^(\s*)(\d+)\((\d+)\)\s*:\s*(.*)$)");
    static const std::regex generic(R"(^(\s*)(ERROR|WARNING):\s*(\d+):(\d+):\s*(.*)$)");
    std::string result;
    for (auto line : split_lines(log)) {
        const std::string l(line);
        std::smatch m;
        if (std::regex_match(l, m, mesa)) {
            const auto loc = locate(std::stoi(m[3]));
            result += fmt::format("{}{}:{}:{}: {}", m[1].str(), loc.file, loc.line, m[4].str(),
                                  m[5].str());
        } else if (std::regex_match(l, m, nvidia)) {
            const auto loc = locate(std::stoi(m[3]));
            result += fmt::format("{}{}:{}: {}", m[1].str(), loc.file, loc.line, m[4].str());
        } else if (std::regex_match(l, m, generic)) {
            const auto loc = locate(std::stoi(m[4]));
            result += fmt::format("{}{}: {}:{}: {}", m[1].str(), m[2].str(), loc.file, loc.line,
                                  m[5].str());
        } else {
            result += l;
        }
        result.push_back('\n');
    }
    return result;
}

std::expected<AssembledShader, std::string> assemble_shader(const ShaderLibrary& library,
                                                            std::string_view name,
                                                            std::span<const ShaderDefine> defines) {
    const ShaderFile* top = library.find(name);
    if (!top) {
        return std::unexpected(fmt::format("no shader named \"{}\"", name));
    }
    const auto lines = split_lines(top->source);
    size_t first = 0;
    while (first < lines.size() && trim(lines[first]).empty())
        ++first;
    if (first == lines.size() || !is_version(lines[first])) {
        return std::unexpected(
            fmt::format("{}:{}: the first line must be #version", name, first + 1));
    }
    Assembler a{library, {}, {}, {}};
    a.emit(trim(lines[first]), std::string(name), static_cast<int>(first) + 1);
    int n = 0;
    for (const auto& d : defines) {
        const bool valid = !d.name.empty() && std::all_of(d.name.begin(), d.name.end(), [](char c) {
            return std::isalnum(static_cast<unsigned char>(c)) || c == '_';
        }) && d.value.find('\n') == std::string::npos;
        if (!valid) {
            return std::unexpected(fmt::format("invalid shader define \"{}\"", d.name));
        }
        a.emit(d.value.empty() ? fmt::format("#define {}", d.name)
                               : fmt::format("#define {} {}", d.name, d.value),
               "<defines>", ++n);
    }
    if (auto r = a.include(*top, true); !r) {
        return std::unexpected(r.error());
    }
    return std::move(a.out);
}

}  // namespace tc
