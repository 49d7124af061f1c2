#pragma once
// Headless OpenGL through EGL, without a window system: prefer a hardware EGL device
// (EGL_EXT_device_enumeration + EGL_EXT_platform_device), else Mesa's surfaceless platform
// (llvmpipe). The context is a core profile of at least 4.3 with direct state access (core in
// 4.5, GL_ARB_direct_state_access before) and is current on the thread that created it.

#include <expected>
#include <string>
#include <vector>

namespace tc::gl {

class EglPlatform {
  public:
    enum class Preference { automatic, device, surfaceless };
    struct Options {
        Preference prefer = Preference::automatic;
        int min_major = 4;
        int min_minor = 3;
    };

    /// Reads TENSORCAST_EGL (device | surfaceless | auto) into Options::prefer.
    static Options options_from_environment();
    /// On failure the message lists every candidate tried and why it failed.
    static std::expected<EglPlatform, std::string> create(const Options& options);

    EglPlatform(EglPlatform&& other) noexcept;
    EglPlatform& operator=(EglPlatform&& other) noexcept;
    EglPlatform(const EglPlatform&) = delete;
    EglPlatform& operator=(const EglPlatform&) = delete;
    ~EglPlatform();

    bool make_current() const;
    const std::string& renderer() const { return renderer_; }        // GL_RENDERER
    const std::string& gl_version() const { return gl_version_; }    // GL_VERSION
    const std::string& description() const { return description_; }  // which EGL path
    bool hardware() const { return hardware_; }

  private:
    EglPlatform() = default;
    void destroy() noexcept;

    void* display_ = nullptr;  // EGLDisplay
    void* context_ = nullptr;  // EGLContext
    std::string renderer_, gl_version_, description_;
    bool hardware_ = false;
};

}  // namespace tc::gl
