#include "spacemouse_usb.hpp"

#include <fmt/format.h>
#include <libusb.h>
#include <algorithm>
#include <limits>
#include <thread>
#include <utility>

namespace tc::client::spacemouse {

namespace {

using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

// deploy/udev/99-tensorcast-spacemouse.rules, verbatim (tests/unit/spacemouse_test.cpp checks).
constexpr std::string_view kUdevRules =
    R"(# tensorcast: access to 3Dconnexion 6-DOF controllers (SpaceMouse, SpaceNavigator, ...) through
# libusb, for the client's drive command: group plugdev (mode 0660) and the user at the seat
# (uaccess).
#
# Install as root, then unplug and replug the device:
#   install -m 0644 deploy/udev/99-tensorcast-spacemouse.rules /etc/udev/rules.d/
#   udevadm control --reload-rules && udevadm trigger
# udev applies the uaccess tag only from files that sort before 73-seat-late.rules; to get it
# without being in plugdev, install the file as 70-tensorcast-spacemouse.rules instead.

# 3Dconnexion's own vendor id: all its products.
SUBSYSTEM=="usb", ENV{DEVTYPE}=="usb_device", ATTR{idVendor}=="256f", MODE="0660", GROUP="plugdev", TAG+="uaccess"
# Logitech's vendor id: only the 3Dconnexion devices sold under it.
SUBSYSTEM=="usb", ENV{DEVTYPE}=="usb_device", ATTR{idVendor}=="046d", ATTR{idProduct}=="c603|c605|c606|c621|c623|c625|c626|c627|c628|c629|c62b", MODE="0660", GROUP="plugdev", TAG+="uaccess"
)";

std::string usb_error_text(int rc) {
    return fmt::format("{} ({})", libusb_error_name(rc), libusb_strerror(rc));
}

UsbError make_error(UsbError::Kind kind, std::string message) {
    return UsbError{kind, std::move(message)};
}

bool matches_filter(const UsbOptions& o, std::uint16_t vid, std::uint16_t pid) {
    if (o.vendor_id && *o.vendor_id != vid) {
        return false;
    }
    if (o.product_id && *o.product_id != pid) {
        return false;
    }
    return o.vendor_id ? true : is_6dof_device(vid, pid);
}

std::string filter_text(const UsbOptions& o) {
    if (o.vendor_id && o.product_id) {
        return fmt::format("{:04x}:{:04x}", *o.vendor_id, *o.product_id);
    }
    if (o.vendor_id) {
        return fmt::format("vendor id {:04x}", *o.vendor_id);
    }
    return fmt::format("vendor ids {:04x} and {:04x}", kVendorLogitech, kVendor3Dconnexion);
}

struct Candidate {
    libusb_device* device = nullptr;
    UsbDeviceEntry entry;
};

/// The matching devices of `list`, the known ones first (the list keeps them alive).
std::vector<Candidate> candidates(libusb_device** list, ssize_t n, const UsbOptions& options) {
    std::vector<Candidate> out;
    for (ssize_t i = 0; i < n; ++i) {
        libusb_device_descriptor d{};
        if (libusb_get_device_descriptor(list[i], &d) != 0) {
            continue;
        }
        if (!matches_filter(options, d.idVendor, d.idProduct)) {
            continue;
        }
        Candidate c;
        c.device = list[i];
        c.entry.vendor_id = d.idVendor;
        c.entry.product_id = d.idProduct;
        c.entry.bus = libusb_get_bus_number(list[i]);
        c.entry.address = libusb_get_device_address(list[i]);
        c.entry.match = identify_device(d.idVendor, d.idProduct);
        out.push_back(std::move(c));
    }
    std::stable_sort(out.begin(), out.end(), [](const Candidate& a, const Candidate& b) {
        return static_cast<int>(a.entry.match.support) < static_cast<int>(b.entry.match.support);
    });
    return out;
}

}  // namespace

std::string_view udev_rules_text() {
    return kUdevRules;
}

std::string permission_help() {
    return fmt::format(
        "To give your user access, install the udev rule and reload udev (as root), then unplug "
        "and replug the device:\n"
        "  install -m 0644 deploy/udev/99-tensorcast-spacemouse.rules /etc/udev/rules.d/\n"
        "  udevadm control --reload-rules && udevadm trigger\n"
        "The rule (deploy/udev/99-tensorcast-spacemouse.rules):\n{}",
        kUdevRules);
}

std::string_view to_string(UsbError::Kind kind) {
    switch (kind) {
        case UsbError::Kind::init_failed:
            return "init_failed";
        case UsbError::Kind::no_device:
            return "no_device";
        case UsbError::Kind::no_permission:
            return "no_permission";
        case UsbError::Kind::busy:
            return "busy";
        case UsbError::Kind::io:
            return "io";
    }
    return "?";
}

std::optional<HidEndpoint> find_hid_endpoint(const libusb_config_descriptor& config) {
    if (config.interface == nullptr) {
        return std::nullopt;
    }
    for (int i = 0; i < config.bNumInterfaces; ++i) {
        const libusb_interface& itf = config.interface[i];
        if (itf.altsetting == nullptr) {
            continue;
        }
        for (int a = 0; a < itf.num_altsetting; ++a) {
            const libusb_interface_descriptor& alt = itf.altsetting[a];
            if (alt.bInterfaceClass != LIBUSB_CLASS_HID || alt.endpoint == nullptr) {
                continue;
            }
            for (int e = 0; e < alt.bNumEndpoints; ++e) {
                const libusb_endpoint_descriptor& ep = alt.endpoint[e];
                const bool interrupt =
                    (ep.bmAttributes & LIBUSB_TRANSFER_TYPE_MASK) == LIBUSB_TRANSFER_TYPE_INTERRUPT;
                const bool in =
                    (ep.bEndpointAddress & LIBUSB_ENDPOINT_DIR_MASK) == LIBUSB_ENDPOINT_IN;
                if (interrupt && in) {
                    return HidEndpoint{alt.bInterfaceNumber, alt.bAlternateSetting,
                                       ep.bEndpointAddress, ep.wMaxPacketSize & 0x7ff};
                }
            }
        }
    }
    return std::nullopt;
}

std::expected<std::vector<UsbDeviceEntry>, UsbError> list_usb_devices(const UsbOptions& options) {
    libusb_context* ctx = nullptr;
    if (const int rc = libusb_init(&ctx); rc != 0) {
        return std::unexpected(make_error(
            UsbError::Kind::init_failed,
            fmt::format("SpaceMouse: libusb_init failed: {}; no USB access", usb_error_text(rc))));
    }
    libusb_device** list = nullptr;
    const ssize_t n = libusb_get_device_list(ctx, &list);
    if (n < 0) {
        libusb_exit(ctx);
        return std::unexpected(
            make_error(UsbError::Kind::io, fmt::format("SpaceMouse: listing USB devices failed: {}",
                                                       usb_error_text(static_cast<int>(n)))));
    }
    std::vector<UsbDeviceEntry> out;
    for (Candidate& c : candidates(list, n, options)) {
        out.push_back(std::move(c.entry));
    }
    libusb_free_device_list(list, 1);
    libusb_exit(ctx);
    return out;
}

// ---- UsbSpaceMouse ------------------------------------------------------------------------

struct UsbSpaceMouse::Impl {
    UsbOptions options;
    libusb_context* ctx = nullptr;
    bool has_hotplug = false;
    libusb_hotplug_callback_handle hotplug_handle = 0;
    bool hotplug_registered = false;
    // Set by the hot-plug callback (inside libusb's event handling, in our thread).
    bool arrival_pending = false;
    bool removal_pending = false;

    libusb_device_handle* handle = nullptr;
    HidEndpoint endpoint;
    bool manual_detach = false;  // we detached the kernel driver ourselves (no auto-detach)
    std::string name;            // of the open (or last) device
    std::string where;           // "046d:c626, bus 1 device 5, interface 0, endpoint 0x81"
    std::vector<std::uint8_t> buffer;
    Clock::time_point last_scan{};
    std::optional<UsbError> last_open_error;  // of the last try_open() that failed

    ~Impl() {
        close_device();
        if (hotplug_registered) {
            libusb_hotplug_deregister_callback(ctx, hotplug_handle);
        }
        if (ctx != nullptr) {
            libusb_exit(ctx);
        }
    }

    void close_device() {
        if (handle == nullptr) {
            return;
        }
        libusb_release_interface(handle, endpoint.interface_number);
        if (manual_detach) {
            libusb_attach_kernel_driver(handle, endpoint.interface_number);
        }
        libusb_close(handle);
        handle = nullptr;
        manual_detach = false;
        removal_pending = false;
    }

    std::string waiting_note() const {
        return has_hotplug
                   ? std::string("waiting for it to be plugged in")
                   : fmt::format("looking for it every {} s",
                                 static_cast<double>(options.rescan_interval.count()) / 1000.0);
    }

    /// Opens `c`, claims its HID interface; on failure the handle is closed again.
    std::expected<void, UsbError> open_device(const Candidate& c) {
        const UsbDeviceEntry& e = c.entry;
        const std::string id = fmt::format("{:04x}:{:04x}", e.vendor_id, e.product_id);
        const std::string label =
            fmt::format("{} ({}, bus {} device {})", e.match.name, id, e.bus, e.address);
        libusb_device_handle* h = nullptr;
        if (const int rc = libusb_open(c.device, &h); rc != 0) {
            if (rc == LIBUSB_ERROR_ACCESS) {
                return std::unexpected(make_error(
                    UsbError::Kind::no_permission,
                    fmt::format("SpaceMouse {}: no permission to open /dev/bus/usb/{:03d}/{:03d} "
                                "({}).\n{}",
                                label, e.bus, e.address, libusb_error_name(rc),
                                permission_help())));
            }
            return std::unexpected(make_error(
                UsbError::Kind::io,
                fmt::format("SpaceMouse {}: opening failed: {}", label, usb_error_text(rc))));
        }
        auto fail = [&](UsbError err) {
            libusb_close(h);
            return std::unexpected(std::move(err));
        };

        std::string product_name(e.match.name);
        libusb_device_descriptor d{};
        if (libusb_get_device_descriptor(c.device, &d) == 0 && d.iProduct != 0) {
            unsigned char text[128] = {};
            const int len =
                libusb_get_string_descriptor_ascii(h, d.iProduct, text, sizeof(text) - 1);
            if (len > 0) {
                const std::string product(reinterpret_cast<const char*>(text),
                                          static_cast<std::size_t>(len));
                if (e.match.support == Support::probable) {
                    // 3Dconnexion also sells 2-D mice and keyboards under its vendor id.
                    for (std::string_view not_6dof : {"CadMouse", "Keyboard", "KMJ"}) {
                        if (product.find(not_6dof) != std::string::npos) {
                            return fail(make_error(
                                UsbError::Kind::no_device,
                                fmt::format("{} \"{}\" is not a 6-DOF device", id, product)));
                        }
                    }
                    product_name =
                        fmt::format("{} (not in the table, probably supported)", product);
                }
            }
        }

        libusb_config_descriptor* config = nullptr;
        if (libusb_get_active_config_descriptor(c.device, &config) != 0 &&
            libusb_get_config_descriptor(c.device, 0, &config) != 0) {
            return fail(
                make_error(UsbError::Kind::io,
                           fmt::format("SpaceMouse {}: no configuration descriptor", label)));
        }
        const auto ep = find_hid_endpoint(*config);
        libusb_free_config_descriptor(config);
        if (!ep) {
            return fail(make_error(
                UsbError::Kind::io,
                fmt::format("SpaceMouse {}: no HID interface with an interrupt IN endpoint",
                            label)));
        }

        bool detached = false;
        if (libusb_set_auto_detach_kernel_driver(h, 1) == LIBUSB_ERROR_NOT_SUPPORTED &&
            libusb_kernel_driver_active(h, ep->interface_number) == 1) {
            if (const int rc = libusb_detach_kernel_driver(h, ep->interface_number); rc != 0) {
                return fail(make_error(
                    rc == LIBUSB_ERROR_ACCESS ? UsbError::Kind::no_permission : UsbError::Kind::io,
                    fmt::format("SpaceMouse {}: detaching the kernel driver "
                                "failed: {}",
                                label, usb_error_text(rc))));
            }
            detached = true;
        }
        if (const int rc = libusb_claim_interface(h, ep->interface_number); rc != 0) {
            if (detached) {
                libusb_attach_kernel_driver(h, ep->interface_number);
            }
            const auto kind = rc == LIBUSB_ERROR_ACCESS ? UsbError::Kind::no_permission
                              : rc == LIBUSB_ERROR_BUSY ? UsbError::Kind::busy
                                                        : UsbError::Kind::io;
            std::string msg = fmt::format("SpaceMouse {}: claiming interface {} failed: {}", label,
                                          ep->interface_number, usb_error_text(rc));
            if (kind == UsbError::Kind::busy) {
                msg += " (another program holds it)";
            } else if (kind == UsbError::Kind::no_permission) {
                msg += ".\n" + permission_help();
            }
            return fail(make_error(kind, std::move(msg)));
        }
        if (ep->alt_setting != 0) {
            libusb_set_interface_alt_setting(h, ep->interface_number, ep->alt_setting);
        }

        handle = h;
        endpoint = *ep;
        manual_detach = detached;
        removal_pending = false;
        name = std::move(product_name);
        where = fmt::format("{}, bus {} device {}, interface {}, endpoint 0x{:02x}", id, e.bus,
                            e.address, ep->interface_number, ep->address);
        buffer.assign(static_cast<std::size_t>(std::max(64, ep->max_packet_size)), 0);
        return {};
    }

    /// The first matching device that opens; the most telling error otherwise (also kept in
    /// last_open_error).
    std::expected<void, UsbError> try_open() {
        auto r = scan_and_open();
        if (r) {
            last_open_error.reset();
        } else {
            last_open_error = r.error();
        }
        return r;
    }

    std::expected<void, UsbError> scan_and_open() {
        libusb_device** list = nullptr;
        const ssize_t n = libusb_get_device_list(ctx, &list);
        if (n < 0) {
            return std::unexpected(make_error(
                UsbError::Kind::io, fmt::format("SpaceMouse: listing USB devices failed: {}",
                                                usb_error_text(static_cast<int>(n)))));
        }
        const std::vector<Candidate> found = candidates(list, n, options);
        std::optional<UsbError> error;
        for (const Candidate& c : found) {
            auto opened = open_device(c);
            if (opened) {
                libusb_free_device_list(list, 1);
                return {};
            }
            // Permission problems say the most; otherwise keep the first error.
            if (!error || (opened.error().kind == UsbError::Kind::no_permission &&
                           error->kind != UsbError::Kind::no_permission)) {
                error = std::move(opened.error());
            }
        }
        libusb_free_device_list(list, 1);
        if (!error || error->kind == UsbError::Kind::no_device) {
            std::string msg = fmt::format(
                "SpaceMouse: no 3Dconnexion 6-DOF controller found on USB ({}){}; the client "
                "goes on without one.\nIf one is plugged in, check `lsusb`; a device that is "
                "listed but cannot be opened needs the udev rule.\n{}",
                filter_text(options), error ? fmt::format(" ({})", error->message) : "",
                permission_help());
            return std::unexpected(make_error(UsbError::Kind::no_device, std::move(msg)));
        }
        return std::unexpected(std::move(*error));
    }
};

namespace {

int LIBUSB_CALL on_hotplug(libusb_context* /*ctx*/, libusb_device* device,
                           libusb_hotplug_event event, void* user_data) {
    auto* impl = static_cast<UsbSpaceMouse::Impl*>(user_data);
    if (event == LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED) {
        libusb_device_descriptor d{};
        if (libusb_get_device_descriptor(device, &d) == 0 &&
            matches_filter(impl->options, d.idVendor, d.idProduct)) {
            impl->arrival_pending = true;
        }
    } else if (event == LIBUSB_HOTPLUG_EVENT_DEVICE_LEFT) {
        if (impl->handle != nullptr && libusb_get_device(impl->handle) == device) {
            impl->removal_pending = true;
        }
    }
    return 0;  // stay registered
}

}  // namespace

UsbSpaceMouse::UsbSpaceMouse(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

UsbSpaceMouse::~UsbSpaceMouse() = default;

std::expected<std::unique_ptr<UsbSpaceMouse>, UsbError> UsbSpaceMouse::open(
    const UsbOptions& options) {
    auto impl = std::make_unique<Impl>();
    impl->options = options;
    impl->options.rescan_interval = std::max(options.rescan_interval, milliseconds(100));
    if (const int rc = libusb_init(&impl->ctx); rc != 0) {
        impl->ctx = nullptr;
        return std::unexpected(make_error(
            UsbError::Kind::init_failed,
            fmt::format("SpaceMouse: libusb_init failed: {}; no USB access, the client goes on "
                        "without a SpaceMouse",
                        usb_error_text(rc))));
    }
    if (options.hotplug && libusb_has_capability(LIBUSB_CAP_HAS_HOTPLUG) != 0) {
        // Registered before the first scan so that no arrival is missed.
        const int rc = libusb_hotplug_register_callback(
            impl->ctx,
            static_cast<libusb_hotplug_event>(LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED |
                                              LIBUSB_HOTPLUG_EVENT_DEVICE_LEFT),
            static_cast<libusb_hotplug_flag>(0), LIBUSB_HOTPLUG_MATCH_ANY, LIBUSB_HOTPLUG_MATCH_ANY,
            LIBUSB_HOTPLUG_MATCH_ANY, &on_hotplug, impl.get(), &impl->hotplug_handle);
        impl->hotplug_registered = rc == LIBUSB_SUCCESS;
        impl->has_hotplug = impl->hotplug_registered;
    }
    impl->last_scan = Clock::now();
    if (auto opened = impl->try_open(); !opened && options.require_device) {
        return std::unexpected(std::move(opened.error()));
    }
    return std::unique_ptr<UsbSpaceMouse>(new UsbSpaceMouse(std::move(impl)));
}

bool UsbSpaceMouse::connected() const {
    return impl_->handle != nullptr;
}

bool UsbSpaceMouse::hotplug() const {
    return impl_->has_hotplug;
}

std::string UsbSpaceMouse::description() const {
    if (impl_->handle != nullptr) {
        return fmt::format("{} ({})", impl_->name, impl_->where);
    }
    const std::string what = impl_->name.empty()
                                 ? fmt::format("a SpaceMouse ({})", filter_text(impl_->options))
                                 : impl_->name;
    return fmt::format("{}: not connected, {}", what, impl_->waiting_note());
}

std::expected<std::optional<std::vector<std::uint8_t>>, std::string> UsbSpaceMouse::read_report(
    milliseconds timeout) {
    Impl& m = *impl_;
    timeout = std::max(timeout, milliseconds(0));
    if (m.handle != nullptr && m.removal_pending) {
        m.close_device();
        m.last_scan = Clock::now();
        return std::unexpected(
            fmt::format("SpaceMouse {} unplugged; {}", m.name, m.waiting_note()));
    }
    if (m.handle != nullptr) {
        int transferred = 0;
        // libusb takes 0 as "no timeout": wait at least 1 ms.
        const auto t = static_cast<unsigned>(
            std::clamp<milliseconds::rep>(timeout.count(), 1, std::numeric_limits<int>::max()));
        const int rc =
            libusb_interrupt_transfer(m.handle, m.endpoint.address, m.buffer.data(),
                                      static_cast<int>(m.buffer.size()), &transferred, t);
        if (transferred > 0 && (rc == 0 || rc == LIBUSB_ERROR_TIMEOUT)) {
            return std::vector<std::uint8_t>(m.buffer.begin(), m.buffer.begin() + transferred);
        }
        if (rc == 0 || rc == LIBUSB_ERROR_TIMEOUT || rc == LIBUSB_ERROR_INTERRUPTED ||
            rc == LIBUSB_ERROR_OVERFLOW) {
            if (m.removal_pending) {
                m.close_device();
                m.last_scan = Clock::now();
                return std::unexpected(
                    fmt::format("SpaceMouse {} unplugged; {}", m.name, m.waiting_note()));
            }
            return std::optional<std::vector<std::uint8_t>>{};
        }
        if (rc == LIBUSB_ERROR_PIPE) {  // the endpoint stalled
            libusb_clear_halt(m.handle, m.endpoint.address);
            return std::optional<std::vector<std::uint8_t>>{};
        }
        const std::string why = usb_error_text(rc);
        m.close_device();
        m.last_scan = Clock::now();
        return std::unexpected(
            fmt::format("SpaceMouse {} lost: {}; {}", m.name, why, m.waiting_note()));
    }

    // Not connected: wait up to `timeout` for the device (hot-plug events, rescans).
    const auto deadline = Clock::now() + timeout;
    for (auto now = Clock::now();; now = Clock::now()) {
        if (m.arrival_pending || now - m.last_scan >= m.options.rescan_interval) {
            m.arrival_pending = false;
            m.last_scan = now;
            if (m.try_open()) {
                return std::optional<std::vector<std::uint8_t>>{};
            }
        }
        if (now >= deadline) {
            break;
        }
        const auto until = std::min(deadline, m.last_scan + m.options.rescan_interval);
        const auto wait = std::chrono::duration_cast<std::chrono::microseconds>(until - now);
        if (m.has_hotplug) {
            timeval tv{};
            tv.tv_sec = static_cast<decltype(tv.tv_sec)>(wait.count() / 1000000);
            tv.tv_usec = static_cast<decltype(tv.tv_usec)>(wait.count() % 1000000);
            libusb_handle_events_timeout_completed(m.ctx, &tv, nullptr);
        } else {
            std::this_thread::sleep_for(wait);
        }
    }
    // A device that is there but cannot be opened says why; otherwise it is just away.
    if (m.last_open_error && m.last_open_error->kind != UsbError::Kind::no_device) {
        return std::unexpected(m.last_open_error->message);
    }
    return std::unexpected(description());
}

std::expected<SpaceMouse, std::string> open_spacemouse(const UsbOptions& options,
                                                       const SpaceMouseSettings& settings,
                                                       const protocol::Camera& camera) {
    auto source = UsbSpaceMouse::open(options);
    if (!source) {
        return std::unexpected(std::move(source.error().message));
    }
    return SpaceMouse::create(std::move(*source), settings, camera);
}

}  // namespace tc::client::spacemouse
