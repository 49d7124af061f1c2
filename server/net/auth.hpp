#pragma once
// Bearer tokens with roles. The token file names each client, its role and either the token or
// the hex SHA-256 of it (so the file need not hold secrets):
//   {"tokens": [{"name": "dr-lee", "role": "presenter", "token": "..."},
//               {"name": "ops", "role": "admin", "sha256": "<64 hex digits>"}]}
// Only digests are kept in memory; a presented token is hashed and compared with every entry.

#include <array>
#include <cstddef>
#include <expected>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json_fwd.hpp>

namespace tc {

/// Ordered: each role may do everything the ones before it may.
enum class Role { viewer, presenter, admin };
std::string_view to_string(Role role);
/// "viewer", "presenter" or "admin" (exactly; no other spelling).
std::optional<Role> role_from_string(std::string_view s);
/// Whether `have` may do what needs `need`.
bool role_allows(Role have, Role need);

struct Identity {
    std::string name;
    Role role = Role::viewer;
    bool operator==(const Identity&) const = default;
};

class TokenStore {
  public:
    /// Tokens given in the file must be at least this long (a shorter one could be guessed).
    static constexpr std::size_t kMinTokenLength = 16;

    /// Reads and checks a token file (see the top of this header). Warns in the log when the file
    /// holds tokens in clear and others than its owner may read it.
    static std::expected<TokenStore, std::string> load_file(const std::filesystem::path& path);
    /// Checks a parsed token file; errors name the entry (`tokens[2] ("ops")`) and the field.
    static std::expected<TokenStore, std::string> from_json(const nlohmann::json& j);

    /// The identity whose token is `presented`, or nullopt. Hashes `presented` and compares the
    /// digest with every entry's (CRYPTO_memcmp, no early exit), so the time taken does not
    /// depend on which entry matches, nor on how much of a token is right.
    std::optional<Identity> authenticate(std::string_view presented) const;

    std::size_t size() const { return entries_.size(); }
    /// The identities, in file order (no secrets).
    std::vector<Identity> identities() const;

    /// Lower-case hex SHA-256 of `data` (64 characters).
    static std::string sha256_hex(std::string_view data);

  private:
    using Digest = std::array<unsigned char, 32>;
    struct Entry {
        Identity who;
        Digest digest;
    };
    static Digest sha256(std::string_view data);
    std::vector<Entry> entries_;
};

/// A new random token: 32 bytes from the OpenSSL CSPRNG (RAND_bytes), base64url without padding
/// (43 characters). For `tensorcast-server token`.
std::expected<std::string, std::string> generate_token();

}  // namespace tc
