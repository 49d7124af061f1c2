#pragma once
// Control messages: JSON text frames with a string "type". The client-message surface and the
// error codes are each declared once (X-macros below); the type names, the decoder and the
// dispatch all come from these lists.

#include <array>
#include <cstdint>
#include <expected>
#include <optional>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include <glm/vec3.hpp>
#include <nlohmann/json.hpp>

#include "tensorcast/protocol/scene.hpp"

namespace tc::protocol {

inline constexpr int kProtocolVersion = 1;
inline constexpr std::string_view kWebSocketPath = "/v1";
/// Largest text message the server reads; longer ones close the connection (1009).
inline constexpr std::size_t kMaxMessageBytes = 64 * 1024;
/// Deepest nesting of objects/arrays accepted in a message (bad_json beyond).
inline constexpr int kMaxJsonDepth = 32;

// X(code, fatal, description). A fatal error is the last message before the server closes the
// connection (with the close code in PROTOCOL.md); after any other the connection goes on.
#define TC_PROTOCOL_ERRORS(X)                                                               \
    X(bad_json, false, "the message is not valid JSON")                                     \
    X(bad_message, false, "the message is not a JSON object with a string \"type\"")        \
    X(unknown_type, false, "the message type is not known")                                 \
    X(bad_field, false, "a field is missing, of the wrong type or out of range")            \
    X(hello_required, false, "the first message must be hello")                             \
    X(protocol_mismatch, false, "the client speaks a protocol version we do not")           \
    X(unknown_dataset, false, "no dataset with that id")                                    \
    X(load_failed, false, "the dataset could not be loaded")                                \
    X(no_dataset, false, "render before any dataset was loaded")                            \
    X(stale_seq, false, "an update's seq is not greater than the last one")                 \
    X(busy, false, "too many renders in flight on this connection")                         \
    X(render_failed, false, "the renderer failed")                                          \
    X(too_costly, false, "the frame costs more than the token's role may ask for")          \
    X(rate_limited, false, "the connection sends faster than its rate limit")               \
    X(shutting_down, false, "the server is shutting down; no new work is accepted")         \
    X(forbidden, false, "the token's role does not allow this")                             \
    X(unknown_session, false, "no review session with that id")                             \
    X(not_in_session, false, "the message needs a joined review session")                   \
    X(in_session, false, "not allowed while in a review session; leave it first")           \
    X(not_driver, false, "only the participant holding the floor may do this")              \
    X(floor_refused, false, "the floor action is not allowed now")                          \
    X(limit_reached, false, "a server limit (sessions, participants, detached) is reached") \
    X(unknown_bookmark, false, "no bookmark with that id")                                  \
    X(storage_failed, false, "the bookmark database failed")                                \
    X(unauthorized, true, "the token is missing or not valid")                              \
    X(timeout, true, "no hello in time, or the connection was idle too long")               \
    X(flood, true, "the connection stayed over its rate limit")                             \
    X(not_reading, true, "the client stopped reading what the server sends")                \
    X(internal, false, "an unexpected server error")

enum class ErrorCode {
#define TC_X(code, fatal, text) code,
    TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X
};
std::string_view to_string(ErrorCode code);
std::optional<ErrorCode> error_code_from_string(std::string_view s);
/// Whether the server closes the connection after sending this error.
bool is_fatal(ErrorCode code);

/// WebSocket close codes the server uses (RFC 6455 section 7.4 and the private range).
namespace close_code {
inline constexpr std::uint16_t normal = 1000;
inline constexpr std::uint16_t going_away = 1001;  // the server shuts down
inline constexpr std::uint16_t policy = 1008;      // flood: over the rate limit for too long
inline constexpr std::uint16_t too_big = 1009;     // a message over kMaxMessageBytes
inline constexpr std::uint16_t internal = 1011;
inline constexpr std::uint16_t unauthorized = 4001;
inline constexpr std::uint16_t timeout = 4008;
inline constexpr std::uint16_t not_reading = 4009;
}  // namespace close_code
/// The close code that follows a fatal error.
std::uint16_t close_code_for(ErrorCode code);

/// Steps of the quality ladder; every frame carries one (frame header byte 34).
enum class Level : std::uint8_t { interactive = 1, full = 2, lossless = 3 };
std::string_view to_string(Level l);
std::optional<Level> level_from_string(std::string_view s);

/// A review-session follower's quality tier (frame header byte 35): `full` is the stream as
/// rendered; `low` the same pixels more compressed; `small` half the size. All from one render.
enum class Tier : std::uint8_t { full = 0, low = 1, small = 2 };
std::string_view to_string(Tier t);
std::optional<Tier> tier_from_string(std::string_view s);

enum class Encoding : std::uint8_t { png = 1, jpeg = 2 };
std::string_view to_string(Encoding e);
std::optional<Encoding> encoding_from_string(std::string_view s);

struct Hello {
    int protocol = kProtocolVersion;
    std::string client;
    std::optional<std::string> token = std::nullopt;
    /// Encodings the client decodes (absent: both).
    std::optional<std::vector<Encoding>> accept = std::nullopt;
};
struct Load {
    std::string dataset;
    std::optional<std::uint64_t> seq = std::nullopt;
    /// Ask for "progress" messages while the dataset is being loaded.
    bool progress = false;
};
struct Update {
    std::uint64_t seq = 0;
    nlohmann::json scene;  // a merge patch, validated when applied
};
struct Render {
    std::optional<std::uint64_t> seq = std::nullopt;
    /// A ladder step: sets the quality preset and the encoding (see PROTOCOL.md).
    std::optional<Level> level = std::nullopt;
    /// Explicit encoding (overrides the level's). Neither: PNG.
    std::optional<Encoding> encoding = std::nullopt;
    /// JPEG quality 1..100 (ignored for PNG); absent: the level's, or 90.
    std::optional<int> quality = std::nullopt;
};
/// Turns the continuous stream of frames on or off.
struct Stream {
    std::optional<std::uint64_t> seq = std::nullopt;
    bool enabled = true;
    /// After the full-quality frame of a still scene, also send a lossless PNG.
    bool lossless = false;
};
/// Acknowledges every stream frame up to and including `frame` (cumulative).
struct Ack {
    std::uint64_t frame = 0;
};

// ---- review sessions (PROTOCOL.md, "Review sessions") ----------------------------------

/// Creates a review session (presenter or admin) on `dataset`, or, forking, from a bookmark's
/// scene; the creator joins it holding the floor.
struct SessionCreate {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::string dataset;  // may be empty with from_bookmark
    std::string name;
    std::optional<std::int64_t> from_bookmark = std::nullopt;
    Tier tier = Tier::full;
};
struct SessionJoin {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::string id;
    Tier tier = Tier::full;
};
struct SessionLeave {
    std::optional<std::uint64_t> seq = std::nullopt;
};
enum class FloorAction { request, cancel, release, grant, deny, take };
std::string_view to_string(FloorAction a);
struct FloorRequest {
    std::optional<std::uint64_t> seq = std::nullopt;
    FloorAction action = FloorAction::request;
    std::optional<std::uint64_t> participant = std::nullopt;  // grant: to whom; deny: whose request
};
/// How this participant views the session: following the shared stream or detached to a
/// private camera, its tier, and whether a still scene is also sent lossless.
struct View {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::optional<bool> follow = std::nullopt;
    std::optional<Tier> tier = std::nullopt;
    std::optional<bool> lossless = std::nullopt;
};
/// A position to point at: normalised screen coordinates ([0,1]^2, origin top left) or world
/// millimetres.
struct Place {
    std::optional<std::array<double, 2>> screen = std::nullopt;
    std::optional<std::array<double, 3>> world = std::nullopt;
};
/// An ephemeral pointer (neither screen nor world: the pointer is hidden).
struct Pointer {
    Place place;
    std::string label;
};
struct Annotate {
    std::optional<std::uint64_t> seq = std::nullopt;
    Place place;
    std::string label;
};
struct AnnotationRemove {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::uint64_t id = 0;
};
struct BookmarkSave {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::string name;
};
struct BookmarkList {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::optional<std::string> session = std::nullopt;
    std::optional<std::string> dataset = std::nullopt;
};
struct BookmarkRestore {
    std::optional<std::uint64_t> seq = std::nullopt;
    std::int64_t id = 0;
};

// X(type name, struct)
#define TC_CLIENT_MESSAGES(X)              \
    X(hello, Hello)                        \
    X(load, Load)                          \
    X(update, Update)                      \
    X(render, Render)                      \
    X(stream, Stream)                      \
    X(ack, Ack)                            \
    X(session_create, SessionCreate)       \
    X(session_join, SessionJoin)           \
    X(session_leave, SessionLeave)         \
    X(floor, FloorRequest)                 \
    X(view, View)                          \
    X(pointer, Pointer)                    \
    X(annotate, Annotate)                  \
    X(annotation_remove, AnnotationRemove) \
    X(bookmark_save, BookmarkSave)         \
    X(bookmark_list, BookmarkList)         \
    X(bookmark_restore, BookmarkRestore)

using ClientMessage = std::variant<
#define TC_X(name, type) type,
    TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
        std::monostate>;

/// An error reply. `seq` is the offending message's seq when it had one; `field` names the
/// offending field when there is one.
struct ProtocolError {
    ErrorCode code = ErrorCode::internal;
    std::string message;
    std::optional<std::uint64_t> seq = std::nullopt;
    std::string field;
    /// Set by the server from the code; in a reply, "fatal": true means the server closes.
    bool fatal() const { return is_fatal(code); }
};

/// Bounds on what an error reply echoes of a client's input: a name it quotes (an unknown
/// member), the whole message and the field (PROTOCOL.md, "Errors").
inline constexpr std::size_t kMaxEchoedNameBytes = 64;
/// hello.client, in UTF-8 bytes.
inline constexpr std::size_t kMaxClientNameBytes = 200;
inline constexpr std::size_t kMaxErrorMessageBytes = 1024;
inline constexpr std::size_t kMaxErrorFieldBytes = 256;
/// `text` cut to at most `max_bytes` bytes on a UTF-8 code point boundary, ending in "…" when
/// it was cut.
std::string truncate_utf8(std::string_view text, std::size_t max_bytes);

/// Deepest {}/[] nesting in a JSON text (brackets inside strings do not count).
int json_nesting_depth(std::string_view text);

/// Decodes one client text message. Never throws.
std::expected<ClientMessage, ProtocolError> parse_client_message(std::string_view text);

/// Encodes a client message (used by the client and by tests).
nlohmann::json to_json(const ClientMessage& message);

/// The message's `seq` (what an error answering it echoes), when it has one.
std::optional<std::uint64_t> seq_of(const ClientMessage& message);
/// The wire "type" of a client message ("none" for the empty alternative).
std::string_view type_name(const ClientMessage& message);

// ---- server -> client -------------------------------------------------------------------

struct DatasetInfo {
    std::string id;
    std::string title;
};

/// What the server offers this connection (welcome.capabilities).
struct Capabilities {
    std::vector<Encoding> encodings;      // what both sides can use
    int max_viewport = kMaxViewportSide;  // per side, pixels
    std::vector<std::string> features;
    // limits
    std::size_t max_message_bytes = kMaxMessageBytes;
    int max_frames_in_flight = 2;   // unacknowledged stream frames
    int max_renders_in_flight = 4;  // on-demand renders
    double rate_per_s = 0.0;        // messages per second, sustained
    double rate_burst = 0.0;
    double idle_timeout_s = 0.0;
    // the quality ladder
    int settle_ms = 150;
    std::string interactive_preset = "interactive";
    int interactive_jpeg_quality = 80;
    bool interactive_subsampled = true;  // 4:2:0
    int full_jpeg_quality = 95;
};

struct Welcome {
    int protocol = kProtocolVersion;
    std::string server;
    std::string renderer;    // GL_RENDERER
    std::string gl_version;  // GL_VERSION
    std::vector<DatasetInfo> datasets;
    std::string user;  // the token's name ("anonymous" on an open server)
    std::string role;  // viewer, presenter or admin
    Capabilities capabilities;
};

/// Sent to every client when the server shuts down; the connection closes (1001) after the
/// frames in flight, within `close_in_ms`.
struct Shutdown {
    std::string reason;
    int close_in_ms = 0;
};

struct Loaded {
    std::string id;
    std::string title;
    glm::vec3 bounds_min{0.0f};
    glm::vec3 bounds_max{0.0f};
    std::array<int, 3> dims{0, 0, 0};
    glm::vec3 spacing_mm{0.0f};
    Camera default_camera;
    std::optional<std::uint64_t> seq = std::nullopt;
    std::optional<std::array<int, 3>> mri_dims =
        std::nullopt;                     // when the dataset has a structural MRI
    std::vector<std::string> warnings;    // suspicious but loadable input
    std::uint64_t non_finite_voxels = 0;  // loaded as empty space
    std::uint64_t cpu_bytes = 0;          // resident memory of its volumes
    std::uint64_t gpu_bytes = 0;          // its textures on the GPU
    double midsagittal_x_mm = 0.0;        // world x of the mirroring plane
};

/// Sent while a load runs, to the connections whose load asked for it.
struct Progress {
    std::string dataset;
    std::string stage;  // "generate", "read tensors", "fit", "read mri", "upload"
    double fraction = 0.0;
    std::optional<std::uint64_t> seq = std::nullopt;
};

nlohmann::json to_json(const Welcome& w);
nlohmann::json to_json(const Shutdown& s);
nlohmann::json to_json(const Loaded& l);
nlohmann::json to_json(const Progress& p);
nlohmann::json to_json(const ProtocolError& e);

/// Decoders for the client side; errors are plain text.
std::expected<Welcome, std::string> welcome_from_json(const nlohmann::json& j);
std::expected<Loaded, std::string> loaded_from_json(const nlohmann::json& j);
std::expected<Progress, std::string> progress_from_json(const nlohmann::json& j);
std::expected<ProtocolError, std::string> error_from_json(const nlohmann::json& j);

}  // namespace tc::protocol
