#pragma once
// What every `tensorcast` subcommand shares: exit codes, the connection options (server URL,
// token, TLS), connecting and saying hello, loading a dataset with progress, and the wording
// of errors (each says what to do).

#include <chrono>
#include <cstdint>
#include <expected>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <string_view>

#include <boost/program_options.hpp>
#include <nlohmann/json.hpp>

#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/server_messages.hpp"
#include "ws_client.hpp"

namespace tc::cli {

// Exit codes, the same for every subcommand (docs/client.md).
inline constexpr int kExitOk = 0;
inline constexpr int kExitFailed = 1;       // a failed expectation (script), a benchmark problem
inline constexpr int kExitUsage = 2;        // bad command line or input file
inline constexpr int kExitConnect = 3;      // cannot connect, TLS, or the token was refused
inline constexpr int kExitServerError = 4;  // the server answered with an error
inline constexpr int kExitOutput = 5;       // cannot write an output file
inline constexpr int kExitProtocol = 6;     // an unexpected reply, or no reply in time

/// The exit-code paragraph of every --help.
std::string exit_codes_help();

struct Failure {
    int code = kExitFailed;
    std::string message;
};

/// Saves a frame's payload as OUT_DIR/NAME, NAME the `pattern` numbered with `number`
/// (frame_output.hpp): the path written. A bad pattern is a usage failure, a failed write an
/// output failure.
std::expected<std::string, Failure> save_numbered_frame(const std::string& out_dir,
                                                        const std::string& pattern,
                                                        std::uint64_t number,
                                                        std::span<const std::uint8_t> payload,
                                                        protocol::Encoding encoding);

/// Prints "tensorcast COMMAND: message" to stderr and returns the code.
int report(std::string_view command, const Failure& f);
/// A usage error: prints it with a pointer to --help and returns kExitUsage.
int usage_error(std::string_view command, const std::string& message);

struct ConnectOptions {
    std::string server = "ws://127.0.0.1:8700";
    std::string token_file;
    std::string ca_file;
    bool insecure = false;
    double timeout_s = 30.0;
    std::chrono::milliseconds timeout() const {
        return std::chrono::milliseconds(static_cast<long>(timeout_s * 1000.0));
    }
};
/// --server, --token-file, --ca, --insecure, --timeout.
void add_connect_options(boost::program_options::options_description& opts, ConnectOptions& o);
/// The token and TLS paragraph of every --help.
std::string connect_help();

/// What a subcommand's --help says around its options: `before` (the usage line and what it
/// does, ending in a blank line) and `after` (after the exit codes: what this command's own
/// exit codes mean).
struct CommandHelp {
    std::string before;
    std::string after;
};
/// Parses a subcommand's command line into `vm` (notified). --help prints `help.before`, the
/// options, the connection paragraph, the exit codes and `help.after`, and returns kExitOk; a
/// bad command line prints a usage error and returns kExitUsage; nullopt: go on.
std::optional<int> parse_command_line(
    std::string_view command, int argc, char** argv,
    const boost::program_options::options_description& opts,
    boost::program_options::variables_map& vm, const CommandHelp& help,
    const boost::program_options::positional_options_description* positional = nullptr);

struct DriveSteps;
/// --orbit-step, --pan-step, --zoom-step: how far one key moves the camera (drive, join).
void add_step_options(boost::program_options::options_description& opts, DriveSteps& steps);
/// --out DIR, --pattern and --no-window: where a stream's frames are saved (drive, join).
/// `what`: which frames ("frames", "every frame").
void add_frame_save_options(boost::program_options::options_description& opts, std::string& out_dir,
                            std::string& pattern, bool& no_window, std::string_view what);

/// The token for hello: --token-file (first line), else $TENSORCAST_TOKEN, else none.
std::expected<std::optional<std::string>, Failure> read_token(const ConnectOptions& o);

/// "code: message (field F)" of an error reply.
std::string describe_error(const protocol::ProtocolError& error);
std::string describe_error(const nlohmann::json& error);
/// The failure an error reply means: exit 3 for unauthorized (with what to do), else 4.
Failure server_failure(const protocol::ProtocolError& error);
Failure server_failure(const nlohmann::json& error);

/// One connection that has said hello.
class Connection;
/// A connection (Connection::open) with `dataset` loaded (seq 1) and its `loaded` reply; on a
/// failure it is reported as `command`'s and its exit code is the error.
struct Loaded {
    std::unique_ptr<Connection> connection;
    protocol::Loaded loaded;
};
std::expected<Loaded, int> connect_and_load(std::string_view command, const ConnectOptions& o,
                                            const std::string& dataset);

class Connection {
  public:
    /// Connects, says hello (with the token) and reads the welcome. `command` names the
    /// subcommand in messages (and in hello.client).
    static std::expected<std::unique_ptr<Connection>, Failure> open(const ConnectOptions& o,
                                                                    std::string command);

    const protocol::Welcome& welcome() const { return welcome_; }
    const nlohmann::json& welcome_json() const { return welcome_json_; }
    client::WsClient& ws() { return *ws_; }
    std::chrono::milliseconds timeout() const { return timeout_; }
    const std::string& command() const { return command_; }

    /// Loads a dataset and waits for `loaded`, showing its progress on stderr (every percent
    /// on a terminal, one line per stage otherwise). Frames and other messages that arrive
    /// meanwhile are skipped.
    std::expected<protocol::Loaded, Failure> load(const std::string& dataset,
                                                  std::optional<std::uint64_t> seq);
    /// Like load, but also returns the reply as JSON (loaded or error) instead of failing on an
    /// error reply.
    std::expected<nlohmann::json, Failure> load_reply(const std::string& dataset,
                                                      std::optional<std::uint64_t> seq);
    std::expected<void, Failure> send(const protocol::ClientMessage& message);
    /// A message as JSON (one the protocol's structs cannot say, such as a test's bad input).
    std::expected<void, Failure> send(const nlohmann::json& message);
    /// The next control message, decoded (frames that come first are skipped); a lost
    /// connection, no message within the timeout or a malformed one is the failure, told as
    /// "waiting for `what`: ...".
    std::expected<protocol::ServerMessage, Failure> next_message(std::string_view what);
    /// The hello message this connection sent (a second one is a barrier: see script).
    nlohmann::json hello_json() const;

  private:
    Connection() = default;
    std::unique_ptr<client::WsClient> ws_;
    protocol::Welcome welcome_;
    nlohmann::json welcome_json_;
    std::optional<std::string> token_;
    std::chrono::milliseconds timeout_{30000};
    std::string command_;
};

/// Parses "X,Y,Z".
std::optional<std::array<float, 3>> parse_vec3(const std::string& s);
/// Parses "WxH" with each side in 1..4096.
std::optional<std::pair<int, int>> parse_size(const std::string& s);

/// Decodes a binary message as a frame; a Failure (kExitProtocol) when it is not one.
std::expected<protocol::DecodedFrame, Failure> decode(const client::Message& m);
/// Decodes a text message as a server control message; a Failure (kExitProtocol) when it is
/// not one (a type this client does not know is std::monostate: skip it).
std::expected<protocol::ServerMessage, Failure> decode_control(const client::Message& m);

/// "interactive lossy JPEG 4:2:0" and the like.
std::string describe_quality(const protocol::FrameHeader& h);

}  // namespace tc::cli
