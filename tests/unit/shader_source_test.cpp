// Shader assembly without a GPU: include resolution, variant defines, line mapping.
#include "raycast/shader_source.hpp"

#include <gtest/gtest.h>

#include <fstream>
#include <iterator>
#include <sstream>

namespace tc {
namespace {

std::vector<std::string> lines_of(const std::string& s) {
    std::vector<std::string> out;
    std::stringstream in(s);
    for (std::string l; std::getline(in, l);)
        out.push_back(l);
    return out;
}

const ShaderFile kFiles[] = {
    {"main.frag", "#version 430 core\n#include \"a.glsl\"\nvoid main() {\n  f();\n}\n"},
    {"a.glsl", "// a\n#include \"b.glsl\"\nfloat f() { return g(); }\n"},
    {"b.glsl", "float g() { return 1.0; }\n"},
    {"twice.frag", "#version 430\n#include \"b.glsl\"\n#  include \"b.glsl\"\nvoid main(){}\n"},
    {"cycle.frag", "#version 430\n#include \"c1.glsl\"\n"},
    {"c1.glsl", "#include \"c2.glsl\"\n"},
    {"c2.glsl", "// x\n#include \"c1.glsl\"\n"},
    {"missing.frag", "#version 430\n\n#include \"nowhere.glsl\"\n"},
    {"malformed.frag", "#version 430\n#include <b.glsl>\n"},
    {"noversion.frag", "void main(){}\n"},
    {"nested_version.frag", "#version 430\n#include \"v.glsl\"\n"},
    {"v.glsl", "#version 450\n"},
};

TEST(ShaderSource, ResolvesIncludesAndMapsEveryLine) {
    const ShaderLibrary lib(kFiles);
    auto r = assemble_shader(lib, "main.frag");
    ASSERT_TRUE(r) << r.error();
    const auto out = lines_of(r->source);
    ASSERT_EQ(out.size(), r->line_map.size());
    EXPECT_EQ(out[0], "#version 430 core");
    // Every output line is the very line of the file the map names.
    for (std::size_t n = 0; n < out.size(); ++n) {
        const auto& loc = r->line_map[n];
        const ShaderFile* f = lib.find(loc.file);
        ASSERT_NE(f, nullptr) << loc.file;
        const auto src = lines_of(std::string(f->source));
        ASSERT_LE(static_cast<std::size_t>(loc.line), src.size());
        EXPECT_EQ(out[n], src[static_cast<std::size_t>(loc.line) - 1]) << "output line " << n + 1;
    }
    // b.glsl's body comes before a.glsl's use of it, and main last.
    EXPECT_LT(r->source.find("float g()"), r->source.find("float f()"));
    EXPECT_LT(r->source.find("float f()"), r->source.find("void main()"));
    EXPECT_EQ(r->locate(3).file, "b.glsl");
    EXPECT_EQ(r->locate(3).line, 1);
}

TEST(ShaderSource, DefinesFollowTheVersionLine) {
    const ShaderLibrary lib(kFiles);
    const std::vector<ShaderDefine> defines{{"WITH_LENS", ""}, {"FILTERS", "3"}};
    auto r = assemble_shader(lib, "main.frag", defines);
    ASSERT_TRUE(r) << r.error();
    const auto out = lines_of(r->source);
    EXPECT_EQ(out[0], "#version 430 core");
    EXPECT_EQ(out[1], "#define WITH_LENS");
    EXPECT_EQ(out[2], "#define FILTERS 3");
    EXPECT_EQ(r->locate(2).file, "<defines>");
    EXPECT_EQ(r->locate(4).file, "a.glsl");
    EXPECT_EQ(r->locate(4).line, 1);
    EXPECT_FALSE(assemble_shader(lib, "main.frag", std::vector<ShaderDefine>{{"BAD NAME", ""}}));
    EXPECT_FALSE(assemble_shader(lib, "main.frag", std::vector<ShaderDefine>{{"X", "1\n#error"}}));
}

TEST(ShaderSource, IncludesEachFileOnce) {
    const ShaderLibrary lib(kFiles);
    auto r = assemble_shader(lib, "twice.frag");
    ASSERT_TRUE(r) << r.error();
    const auto first = r->source.find("float g()");
    ASSERT_NE(first, std::string::npos);
    EXPECT_EQ(r->source.find("float g()", first + 1), std::string::npos);
}

TEST(ShaderSource, ErrorsNameTheFileAndLine) {
    const ShaderLibrary lib(kFiles);
    auto cycle = assemble_shader(lib, "cycle.frag");
    ASSERT_FALSE(cycle);
    EXPECT_NE(cycle.error().find("c2.glsl:2: include cycle"), std::string::npos) << cycle.error();
    EXPECT_NE(cycle.error().find("c1.glsl -> c2.glsl -> c1.glsl"), std::string::npos);
    auto missing = assemble_shader(lib, "missing.frag");
    ASSERT_FALSE(missing);
    EXPECT_NE(missing.error().find("missing.frag:3"), std::string::npos) << missing.error();
    EXPECT_NE(missing.error().find("nowhere.glsl"), std::string::npos);
    auto malformed = assemble_shader(lib, "malformed.frag");
    ASSERT_FALSE(malformed);
    EXPECT_NE(malformed.error().find("malformed.frag:2"), std::string::npos);
    EXPECT_FALSE(assemble_shader(lib, "noversion.frag"));
    auto nested = assemble_shader(lib, "nested_version.frag");
    ASSERT_FALSE(nested);
    EXPECT_NE(nested.error().find("v.glsl:1"), std::string::npos);
    EXPECT_FALSE(assemble_shader(lib, "absent.frag"));
}

TEST(ShaderSource, MapsCompilerLogsOfSeveralDrivers) {
    const ShaderLibrary lib(kFiles);
    auto r = assemble_shader(lib, "main.frag");
    ASSERT_TRUE(r);
    // Output line 4 is a.glsl line 3; line 6 is main.frag line 4.
    ASSERT_EQ(r->locate(4).file, "a.glsl");
    ASSERT_EQ(r->locate(6).file, "main.frag");
    const std::string mesa = r->map_log("0:4(7): error: `h' undeclared\n");
    EXPECT_EQ(mesa, "a.glsl:3:7: error: `h' undeclared\n");
    const std::string nvidia = r->map_log("0(6) : error C1008: undefined variable \"h\"");
    EXPECT_EQ(nvidia, "main.frag:4: error C1008: undefined variable \"h\"\n");
    const std::string generic = r->map_log("ERROR: 0:4: 'h' : undeclared identifier");
    EXPECT_EQ(generic, "ERROR: a.glsl:3: 'h' : undeclared identifier\n");
    EXPECT_EQ(r->map_log("some other text"), "some other text\n");
    EXPECT_EQ(r->locate(999).file, "?");
}

TEST(ShaderSource, EveryEmbeddedTopLevelShaderAssembles) {
    const auto& lib = ShaderLibrary::embedded();
    ASSERT_NE(lib.find("raycast.frag"), nullptr);
    ASSERT_NE(lib.find("fullscreen.vert"), nullptr);
    int top_level = 0;
    for (const auto& f : lib.files()) {
        if (f.name.ends_with(".glsl"))
            continue;
        ++top_level;
        auto r = assemble_shader(lib, f.name);
        EXPECT_TRUE(r) << f.name << ": " << (r ? "" : r.error());
    }
    EXPECT_GE(top_level, 2);
    // The embedded text is the file on disk, byte for byte.
    for (const auto& f : lib.files()) {
        std::ifstream in(std::string(TENSORCAST_SOURCE_DIR "/shaders/") + std::string(f.name),
                         std::ios::binary);
        ASSERT_TRUE(in) << f.name;
        const std::string disk((std::istreambuf_iterator<char>(in)),
                               std::istreambuf_iterator<char>());
        EXPECT_EQ(disk, f.source) << f.name;
    }
    auto r = assemble_shader(lib, "raycast.frag");
    ASSERT_TRUE(r);
    EXPECT_NE(r->source.find("float tensor_fa(Tensor t)"), std::string::npos);
    EXPECT_NE(r->source.find("Ray camera_ray("), std::string::npos);
}

}  // namespace
}  // namespace tc
