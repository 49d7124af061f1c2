#include "frame_window.hpp"

#include <fmt/format.h>

#include <cstdlib>

#ifdef TENSORCAST_HAVE_SDL2
#include <SDL.h>
#endif

namespace tc::cli {

#ifdef TENSORCAST_HAVE_SDL2

struct FrameWindow::Impl {
    SDL_Window* window = nullptr;
    SDL_Renderer* renderer = nullptr;
    SDL_Texture* texture = nullptr;
    int tex_w = 0, tex_h = 0;
    bool dragging_left = false, dragging_right = false;
    ~Impl() {
        if (texture)
            SDL_DestroyTexture(texture);
        if (renderer)
            SDL_DestroyRenderer(renderer);
        if (window)
            SDL_DestroyWindow(window);
        SDL_QuitSubSystem(SDL_INIT_VIDEO);
        SDL_Quit();
    }
};

FrameWindow::FrameWindow() : impl_(std::make_unique<Impl>()) {}
FrameWindow::~FrameWindow() = default;

std::expected<std::unique_ptr<FrameWindow>, std::string> FrameWindow::open(const std::string& title,
                                                                           int width, int height) {
    const char* x = std::getenv("DISPLAY");
    const char* wl = std::getenv("WAYLAND_DISPLAY");
    if ((!x || !*x) && (!wl || !*wl))
        return std::unexpected("no display (DISPLAY is not set)");
    // The drive loop handles SIGINT/SIGTERM itself.
    SDL_SetHint(SDL_HINT_NO_SIGNAL_HANDLERS, "1");
    if (SDL_InitSubSystem(SDL_INIT_VIDEO) != 0)
        return std::unexpected(fmt::format("SDL cannot open the display: {}", SDL_GetError()));
    std::unique_ptr<FrameWindow> w(new FrameWindow());
    auto& m = *w->impl_;
    m.window = SDL_CreateWindow(title.c_str(), SDL_WINDOWPOS_UNDEFINED, SDL_WINDOWPOS_UNDEFINED,
                                width, height, SDL_WINDOW_RESIZABLE | SDL_WINDOW_SHOWN);
    if (!m.window)
        return std::unexpected(fmt::format("SDL cannot open a window: {}", SDL_GetError()));
    m.renderer = SDL_CreateRenderer(m.window, -1, SDL_RENDERER_PRESENTVSYNC);
    if (!m.renderer)
        m.renderer = SDL_CreateRenderer(m.window, -1, SDL_RENDERER_SOFTWARE);
    if (!m.renderer)
        return std::unexpected(fmt::format("SDL cannot draw in the window: {}", SDL_GetError()));
    SDL_SetHint(SDL_HINT_RENDER_SCALE_QUALITY, "linear");
    SDL_SetRenderDrawColor(m.renderer, 0, 0, 0, 255);
    SDL_RenderClear(m.renderer);
    SDL_RenderPresent(m.renderer);
    return w;
}

void FrameWindow::show(const Image& image) {
    auto& m = *impl_;
    if (!m.texture || m.tex_w != image.width || m.tex_h != image.height) {
        if (m.texture)
            SDL_DestroyTexture(m.texture);
        m.texture = SDL_CreateTexture(m.renderer, SDL_PIXELFORMAT_RGBA32,
                                      SDL_TEXTUREACCESS_STREAMING, image.width, image.height);
        m.tex_w = image.width;
        m.tex_h = image.height;
        if (!m.texture)
            return;
    }
    SDL_UpdateTexture(m.texture, nullptr, image.rgba.data(), image.width * 4);
    SDL_RenderClear(m.renderer);
    SDL_RenderCopy(m.renderer, m.texture, nullptr, nullptr);
    SDL_RenderPresent(m.renderer);
}

void FrameWindow::set_title(const std::string& title) {
    SDL_SetWindowTitle(impl_->window, title.c_str());
}

std::string FrameWindow::driver() const {
    const char* d = SDL_GetCurrentVideoDriver();
    return d ? d : "?";
}

WindowEvents FrameWindow::poll() {
    auto& m = *impl_;
    WindowEvents ev;
    SDL_Event e;
    int win_h = 1;
    SDL_GetWindowSize(m.window, nullptr, &win_h);
    while (SDL_PollEvent(&e)) {
        switch (e.type) {
            case SDL_QUIT:
                ev.closed = true;
                break;
            case SDL_WINDOWEVENT:
                if (e.window.event == SDL_WINDOWEVENT_SIZE_CHANGED)
                    ev.resized = std::pair{e.window.data1, e.window.data2};
                break;
            case SDL_KEYDOWN: {
                const SDL_Keycode k = e.key.keysym.sym;
                const bool shift = (e.key.keysym.mod & KMOD_SHIFT) != 0;
                std::optional<Action> a;
                switch (k) {
                    case SDLK_LEFT:
                        a = shift ? Action::pan_left : Action::orbit_left;
                        break;
                    case SDLK_RIGHT:
                        a = shift ? Action::pan_right : Action::orbit_right;
                        break;
                    case SDLK_UP:
                        a = shift ? Action::pan_up : Action::orbit_up;
                        break;
                    case SDLK_DOWN:
                        a = shift ? Action::pan_down : Action::orbit_down;
                        break;
                    case SDLK_KP_PLUS:
                        a = Action::zoom_in;
                        break;
                    case SDLK_KP_MINUS:
                        a = Action::zoom_out;
                        break;
                    case SDLK_ESCAPE:
                        a = Action::quit;
                        break;
                    default:
                        break;
                }
                if (a)
                    ev.actions.push_back(*a);
                break;
            }
            case SDL_TEXTINPUT:
                // Printable keys arrive as text (so '+' and '?' work on every layout).
                for (const char* c = e.text.text; *c; ++c) {
                    if (auto a = action_for_key(*c))
                        ev.actions.push_back(*a);
                }
                break;
            case SDL_MOUSEBUTTONDOWN:
            case SDL_MOUSEBUTTONUP: {
                const bool down = e.type == SDL_MOUSEBUTTONDOWN;
                if (e.button.button == SDL_BUTTON_LEFT)
                    m.dragging_left = down;
                if (e.button.button == SDL_BUTTON_RIGHT)
                    m.dragging_right = down;
                break;
            }
            case SDL_MOUSEMOTION:
                if (m.dragging_left) {
                    // Half a turn across the window's height.
                    ev.orbit_dx += 180.0 * e.motion.xrel / win_h;
                    ev.orbit_dy += 180.0 * e.motion.yrel / win_h;
                } else if (m.dragging_right) {
                    ev.pan_dx -= static_cast<double>(e.motion.xrel) / win_h;
                    ev.pan_dy += static_cast<double>(e.motion.yrel) / win_h;
                }
                break;
            case SDL_MOUSEWHEEL:
                ev.wheel += e.wheel.y;
                break;
            default:
                break;
        }
    }
    return ev;
}

#else  // no SDL2

struct FrameWindow::Impl {};
FrameWindow::FrameWindow() : impl_(std::make_unique<Impl>()) {}
FrameWindow::~FrameWindow() = default;
std::expected<std::unique_ptr<FrameWindow>, std::string> FrameWindow::open(const std::string&, int,
                                                                           int) {
    return std::unexpected("built without SDL2 (install libsdl2-dev and rebuild)");
}
void FrameWindow::show(const Image&) {}
void FrameWindow::set_title(const std::string&) {}
WindowEvents FrameWindow::poll() {
    return {};
}
std::string FrameWindow::driver() const {
    return "none";
}

#endif

}  // namespace tc::cli
