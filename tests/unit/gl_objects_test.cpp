// GL object wrappers: ownership contracts, checked without a GL context through a test trait
// that counts deletions instead of calling GL.
#include "gl/objects.hpp"

#include <gtest/gtest.h>

#include <vector>

namespace {

struct CountingTraits {
    static inline std::vector<GLuint> destroyed;
    static void destroy(GLuint n) noexcept { destroyed.push_back(n); }
};
using Counted = tc::gl::Object<CountingTraits>;

static_assert(tc::gl::kIsGlOwner<Counted>);
static_assert(!std::is_copy_constructible_v<tc::gl::Program>);
static_assert(std::is_nothrow_move_constructible_v<tc::gl::Framebuffer>);
// Empty construction is a constant expression: it cannot call into GL.
constexpr tc::gl::Texture kEmptyTexture{};
static_assert(kEmptyTexture.empty() && kEmptyTexture.name() == 0);

class GlObjects : public ::testing::Test {
  protected:
    void SetUp() override { CountingTraits::destroyed.clear(); }
};

TEST_F(GlObjects, DefaultIsEmptyAndDestroysNothing) {
    {
        Counted c;
        EXPECT_TRUE(c.empty());
        EXPECT_FALSE(static_cast<bool>(c));
    }
    EXPECT_TRUE(CountingTraits::destroyed.empty());
}

TEST_F(GlObjects, OwnedNameIsDestroyedExactlyOnce) {
    {
        Counted c(7);
        EXPECT_EQ(c.name(), 7u);
    }
    EXPECT_EQ(CountingTraits::destroyed, std::vector<GLuint>{7});
}

TEST_F(GlObjects, MoveTransfersOwnershipAndEmptiesTheSource) {
    {
        Counted a(3);
        Counted b(std::move(a));
        EXPECT_TRUE(a.empty());  // NOLINT(bugprone-use-after-move): the contract under test
        EXPECT_EQ(b.name(), 3u);
    }
    EXPECT_EQ(CountingTraits::destroyed, std::vector<GLuint>{3});
}

TEST_F(GlObjects, MoveAssignDestroysTheOldName) {
    Counted a(1), b(2);
    a = std::move(b);
    EXPECT_EQ(CountingTraits::destroyed, std::vector<GLuint>{1});
    EXPECT_EQ(a.name(), 2u);
    EXPECT_TRUE(b.empty());  // NOLINT(bugprone-use-after-move)
    auto& self = a;
    a = std::move(self);  // self-move keeps the name
    EXPECT_EQ(a.name(), 2u);
    a.reset();
    EXPECT_EQ(CountingTraits::destroyed, (std::vector<GLuint>{1, 2}));
    a.reset();  // reset of an empty object is a no-op
    EXPECT_EQ(CountingTraits::destroyed.size(), 2u);
}

TEST_F(GlObjects, ReleaseGivesUpOwnership) {
    GLuint raw = 0;
    {
        Counted a(9);
        raw = a.release();
        EXPECT_TRUE(a.empty());
    }
    EXPECT_EQ(raw, 9u);
    EXPECT_TRUE(CountingTraits::destroyed.empty());
}

TEST_F(GlObjects, RealWrappersCanBeHeldBeforeAnyContext) {
    struct Holder {
        tc::gl::Texture t;
        tc::gl::Program p;
        tc::gl::Framebuffer f;
    };
    Holder h;  // no context exists in this process: must not crash or call GL
    Holder moved = std::move(h);
    EXPECT_TRUE(moved.t.empty() && moved.p.empty() && moved.f.empty());
}

}  // namespace
