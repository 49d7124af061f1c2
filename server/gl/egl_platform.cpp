#include "gl/egl_platform.hpp"

#include <fmt/format.h>
#include <cstdlib>
#include <cstring>
#include <utility>

#include <EGL/egl.h>
#include <EGL/eglext.h>

#include "gl/gl.hpp"

namespace tc::gl {
namespace {

bool has_extension(const char* list, const char* name) {
    if (!list)
        return false;
    const size_t n = std::strlen(name);
    for (const char* p = list; (p = std::strstr(p, name)) != nullptr; p += n) {
        if ((p == list || p[-1] == ' ') && (p[n] == ' ' || p[n] == '\0'))
            return true;
    }
    return false;
}

std::string egl_error_name(EGLint e) {
    switch (e) {
        case EGL_SUCCESS:
            return "EGL_SUCCESS";
        case EGL_NOT_INITIALIZED:
            return "EGL_NOT_INITIALIZED";
        case EGL_BAD_ACCESS:
            return "EGL_BAD_ACCESS";
        case EGL_BAD_ALLOC:
            return "EGL_BAD_ALLOC";
        case EGL_BAD_ATTRIBUTE:
            return "EGL_BAD_ATTRIBUTE";
        case EGL_BAD_CONFIG:
            return "EGL_BAD_CONFIG";
        case EGL_BAD_CONTEXT:
            return "EGL_BAD_CONTEXT";
        case EGL_BAD_DISPLAY:
            return "EGL_BAD_DISPLAY";
        case EGL_BAD_MATCH:
            return "EGL_BAD_MATCH";
        case EGL_BAD_PARAMETER:
            return "EGL_BAD_PARAMETER";
        default:
            return fmt::format("EGL error 0x{:04x}", e);
    }
}

bool has_gl_extension(const char* name) {
    GLint n = 0;
    glGetIntegerv(GL_NUM_EXTENSIONS, &n);
    for (GLint i = 0; i < n; ++i) {
        const auto* e = glGetStringi(GL_EXTENSIONS, static_cast<GLuint>(i));
        if (e && std::strcmp(reinterpret_cast<const char*>(e), name) == 0)
            return true;
    }
    return false;
}

struct Candidate {
    std::string description;
    EGLenum platform;
    void* native;
    bool hardware;
};

/// Tries one display; on success fills `out` and returns an empty string, else the reason.
std::string try_candidate(const Candidate& c, PFNEGLGETPLATFORMDISPLAYEXTPROC get_display,
                          const EglPlatform::Options& opt, EGLDisplay& dpy_out,
                          EGLContext& ctx_out) {
    EGLDisplay dpy = get_display(c.platform, c.native, nullptr);
    if (dpy == EGL_NO_DISPLAY)
        return "no display (" + egl_error_name(eglGetError()) + ")";
    EGLint major = 0, minor = 0;
    if (!eglInitialize(dpy, &major, &minor)) {
        return "eglInitialize failed (" + egl_error_name(eglGetError()) + ")";
    }
    auto fail = [&](std::string why) {
        eglTerminate(dpy);
        return why;
    };
    const char* exts = eglQueryString(dpy, EGL_EXTENSIONS);
    if (!has_extension(exts, "EGL_KHR_surfaceless_context")) {
        return fail("EGL_KHR_surfaceless_context is missing");
    }
    if (!eglBindAPI(EGL_OPENGL_API)) {
        return fail("desktop OpenGL is not offered (" + egl_error_name(eglGetError()) + ")");
    }
    EGLConfig config = nullptr;  // EGL_NO_CONFIG_KHR
    if (!has_extension(exts, "EGL_KHR_no_config_context")) {
        const EGLint attribs[] = {EGL_RENDERABLE_TYPE, EGL_OPENGL_BIT, EGL_NONE};
        EGLint count = 0;
        if (!eglChooseConfig(dpy, attribs, &config, 1, &count) || count < 1) {
            return fail("no EGL config with EGL_OPENGL_BIT");
        }
    }
    std::string tried;
    for (int want_minor : {6, 5, 4, 3, 2, 1, 0}) {
        const int want_major = 4;
        if (want_major == opt.min_major && want_minor < opt.min_minor)
            break;
        const EGLint ctx_attribs[] = {EGL_CONTEXT_MAJOR_VERSION,
                                      want_major,
                                      EGL_CONTEXT_MINOR_VERSION,
                                      want_minor,
                                      EGL_CONTEXT_OPENGL_PROFILE_MASK,
                                      EGL_CONTEXT_OPENGL_CORE_PROFILE_BIT,
                                      EGL_NONE};
        EGLContext ctx = eglCreateContext(dpy, config, EGL_NO_CONTEXT, ctx_attribs);
        if (ctx == EGL_NO_CONTEXT) {
            tried +=
                fmt::format(" {}.{}:{}", want_major, want_minor, egl_error_name(eglGetError()));
            continue;
        }
        if (!eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, ctx)) {
            tried += fmt::format(" {}.{}:eglMakeCurrent {}", want_major, want_minor,
                                 egl_error_name(eglGetError()));
            eglDestroyContext(dpy, ctx);
            continue;
        }
        // The renderer uses direct state access: core in 4.5, an extension before that.
        GLint got_major = 0, got_minor = 0;
        glGetIntegerv(GL_MAJOR_VERSION, &got_major);
        glGetIntegerv(GL_MINOR_VERSION, &got_minor);
        if (got_major == 4 && got_minor < 5 && !has_gl_extension("GL_ARB_direct_state_access")) {
            tried += fmt::format(" {}.{}:no GL_ARB_direct_state_access", got_major, got_minor);
            eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
            eglDestroyContext(dpy, ctx);
            break;
        }
        dpy_out = dpy;
        ctx_out = ctx;
        return {};
    }
    return fail(fmt::format("no OpenGL {}.{}+ core context (tried{})", opt.min_major, opt.min_minor,
                            tried));
}

}  // namespace

EglPlatform::Options EglPlatform::options_from_environment() {
    Options o;
    if (const char* v = std::getenv("TENSORCAST_EGL")) {
        const std::string s(v);
        if (s == "device")
            o.prefer = Preference::device;
        if (s == "surfaceless")
            o.prefer = Preference::surfaceless;
    }
    return o;
}

std::expected<EglPlatform, std::string> EglPlatform::create(const Options& opt) {
    const char* client_exts = eglQueryString(EGL_NO_DISPLAY, EGL_EXTENSIONS);
    if (!client_exts) {
        return std::unexpected(
            "EGL is unusable: no client extensions (is libEGL with a vendor library installed?)");
    }
    auto get_display = reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(
        eglGetProcAddress("eglGetPlatformDisplayEXT"));
    if (!get_display) {
        return std::unexpected("EGL lacks eglGetPlatformDisplayEXT (EGL_EXT_platform_base)");
    }
    std::vector<Candidate> hardware, software;
    std::string log;
    if (has_extension(client_exts, "EGL_EXT_device_enumeration") &&
        has_extension(client_exts, "EGL_EXT_platform_device")) {
        auto query_devices =
            reinterpret_cast<PFNEGLQUERYDEVICESEXTPROC>(eglGetProcAddress("eglQueryDevicesEXT"));
        auto query_string = reinterpret_cast<PFNEGLQUERYDEVICESTRINGEXTPROC>(
            eglGetProcAddress("eglQueryDeviceStringEXT"));
        EGLDeviceEXT devices[16];
        EGLint count = 0;
        if (query_devices && query_string && query_devices(16, devices, &count)) {
            for (EGLint i = 0; i < count; ++i) {
                const char* dexts = query_string(devices[i], EGL_EXTENSIONS);
                const bool is_software = has_extension(dexts, "EGL_MESA_device_software");
                std::string desc = fmt::format("EGL device {}", i);
                if (has_extension(dexts, "EGL_EXT_device_drm")) {
                    if (const char* file = query_string(devices[i], EGL_DRM_DEVICE_FILE_EXT)) {
                        desc += fmt::format(" ({})", file);
                    }
                }
                if (is_software)
                    desc += " (software)";
                (is_software ? software : hardware)
                    .push_back({desc, EGL_PLATFORM_DEVICE_EXT, devices[i], !is_software});
            }
        } else {
            log += "\n  device enumeration: eglQueryDevicesEXT failed";
        }
    } else {
        log += "\n  device enumeration: EGL_EXT_device_enumeration/EGL_EXT_platform_device missing";
    }
    std::vector<Candidate> order;
    const bool surfaceless_ok = has_extension(client_exts, "EGL_MESA_platform_surfaceless");
    const Candidate surfaceless{"Mesa surfaceless platform", EGL_PLATFORM_SURFACELESS_MESA,
                                EGL_DEFAULT_DISPLAY, false};
    if (opt.prefer != Preference::surfaceless) {
        order.insert(order.end(), hardware.begin(), hardware.end());
    }
    if (opt.prefer != Preference::device) {
        if (surfaceless_ok) {
            order.push_back(surfaceless);
        } else {
            log += "\n  Mesa surfaceless platform: EGL_MESA_platform_surfaceless missing";
        }
        order.insert(order.end(), software.begin(), software.end());
    }
    if (hardware.empty() && opt.prefer != Preference::surfaceless) {
        log += "\n  hardware EGL devices: none found";
    }
    for (const auto& c : order) {
        EGLDisplay dpy = EGL_NO_DISPLAY;
        EGLContext ctx = EGL_NO_CONTEXT;
        std::string why = try_candidate(c, get_display, opt, dpy, ctx);
        if (!why.empty()) {
            log += fmt::format("\n  {}: {}", c.description, why);
            continue;
        }
        EglPlatform p;
        p.display_ = dpy;
        p.context_ = ctx;
        p.hardware_ = c.hardware;
        p.description_ = c.description;
        auto str = [](GLenum e) {
            const auto* s = glGetString(e);
            return s ? std::string(reinterpret_cast<const char*>(s)) : std::string("?");
        };
        p.renderer_ = str(GL_RENDERER);
        p.gl_version_ = str(GL_VERSION);
        return p;
    }
    return std::unexpected(fmt::format(
        "no headless OpenGL {}.{} core context could be created. Tried:{}", opt.min_major,
        opt.min_minor, log.empty() ? std::string("\n  (no EGL candidates)") : log));
}

EglPlatform::EglPlatform(EglPlatform&& o) noexcept
    : display_(std::exchange(o.display_, nullptr)),
      context_(std::exchange(o.context_, nullptr)),
      renderer_(std::move(o.renderer_)),
      gl_version_(std::move(o.gl_version_)),
      description_(std::move(o.description_)),
      hardware_(o.hardware_) {}

EglPlatform& EglPlatform::operator=(EglPlatform&& o) noexcept {
    if (this != &o) {
        destroy();
        display_ = std::exchange(o.display_, nullptr);
        context_ = std::exchange(o.context_, nullptr);
        renderer_ = std::move(o.renderer_);
        gl_version_ = std::move(o.gl_version_);
        description_ = std::move(o.description_);
        hardware_ = o.hardware_;
    }
    return *this;
}

EglPlatform::~EglPlatform() {
    destroy();
}

void EglPlatform::destroy() noexcept {
    if (display_) {
        eglMakeCurrent(display_, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
        if (context_)
            eglDestroyContext(display_, context_);
        eglTerminate(display_);
    }
    display_ = nullptr;
    context_ = nullptr;
}

bool EglPlatform::make_current() const {
    return display_ && eglMakeCurrent(display_, EGL_NO_SURFACE, EGL_NO_SURFACE, context_);
}

}  // namespace tc::gl
