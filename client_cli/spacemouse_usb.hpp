#pragma once
// The libusb side of SpaceMouse support: `UsbSpaceMouse`, a HidSource that finds a 3Dconnexion
// 6-DOF controller, claims its HID interface and reads its interrupt IN endpoint, following the
// device as it is unplugged and plugged in again (libusb hot-plug where available, otherwise a
// rescan every few seconds).
//
// While the client holds the device, the kernel's usbhid driver is detached from it (libusb
// reattaches it on release), so spacenavd and other programs do not see it meanwhile.
// Single-threaded: hot-plug callbacks run inside read_report().

#include <chrono>
#include <cstdint>
#include <expected>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "spacemouse.hpp"

struct libusb_config_descriptor;

namespace tc::client::spacemouse {

/// The rules of deploy/udev/99-tensorcast-spacemouse.rules, verbatim (a test keeps them equal).
std::string_view udev_rules_text();
/// How to grant access: the install and reload commands and the rules; part of the "no device"
/// and "no permission" errors.
std::string permission_help();

struct HidEndpoint {
    int interface_number = 0;
    int alt_setting = 0;
    std::uint8_t address = 0;  // with the IN bit (0x80)
    int max_packet_size = 0;
};
/// The first HID interface (class 3) of `config` with an interrupt IN endpoint.
std::optional<HidEndpoint> find_hid_endpoint(const libusb_config_descriptor& config);

struct UsbError {
    enum class Kind {
        init_failed,    // libusb_init failed
        no_device,      // no matching device on the bus
        no_permission,  // LIBUSB_ERROR_ACCESS: the udev rule is missing
        busy,           // another program holds the interface
        io,             // anything else
    };
    Kind kind = Kind::io;
    /// Complete and self-explanatory (with the udev rule for no_device and no_permission).
    std::string message;
};
std::string_view to_string(UsbError::Kind kind);

struct UsbOptions {
    /// Only devices with this vendor id (and product id); otherwise any known or probable
    /// 3Dconnexion 6-DOF device, the known ones first.
    std::optional<std::uint16_t> vendor_id;
    std::optional<std::uint16_t> product_id;
    /// false: open() succeeds without a device and read_report() waits for one to arrive.
    bool require_device = true;
    /// Use libusb hot-plug events where the platform has them.
    bool hotplug = true;
    /// While no device is open: look for one this often (also with hot-plug, as a fallback for
    /// a device whose node was not yet accessible when it arrived). At least 100 ms.
    std::chrono::milliseconds rescan_interval{3000};
};

/// A matching device on the bus, not opened.
struct UsbDeviceEntry {
    std::uint16_t vendor_id = 0;
    std::uint16_t product_id = 0;
    int bus = 0;
    int address = 0;
    DeviceMatch match;
};
/// The matching devices present now (for `tensorcast drive --list-devices` and the tests).
std::expected<std::vector<UsbDeviceEntry>, UsbError> list_usb_devices(
    const UsbOptions& options = {});

class UsbSpaceMouse final : public HidSource {
  public:
    /// libusb_init, the hot-plug callback, then the first matching device that opens.
    static std::expected<std::unique_ptr<UsbSpaceMouse>, UsbError> open(
        const UsbOptions& options = {});
    ~UsbSpaceMouse() override;
    UsbSpaceMouse(const UsbSpaceMouse&) = delete;
    UsbSpaceMouse& operator=(const UsbSpaceMouse&) = delete;

    /// A report, nullopt after `timeout` without one (a timeout of 0 waits 1 ms), or an error
    /// when the device went away (then, on later calls, "disconnected" while it is away: they
    /// wait up to `timeout` for it and return nullopt once it is open again).
    std::expected<std::optional<std::vector<std::uint8_t>>, std::string> read_report(
        std::chrono::milliseconds timeout) override;
    /// "SpaceNavigator (046d:c626, bus 1 device 5, interface 0, endpoint 0x81)", or what it
    /// waits for.
    std::string description() const override;

    bool connected() const;
    /// Whether libusb hot-plug events are in use (else: rescans).
    bool hotplug() const;

    struct Impl;

  private:
    explicit UsbSpaceMouse(std::unique_ptr<Impl> impl);
    std::unique_ptr<Impl> impl_;
};

/// UsbSpaceMouse::open and SpaceMouse::create in one; the error is the message to show (the
/// client goes on without the device).
std::expected<SpaceMouse, std::string> open_spacemouse(const UsbOptions& options,
                                                       const SpaceMouseSettings& settings,
                                                       const protocol::Camera& camera);

}  // namespace tc::client::spacemouse
