#include "net/auth.hpp"

#include <fmt/format.h>
#include <openssl/crypto.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/rand.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <nlohmann/json.hpp>
#include <sstream>

#include "core/log.hpp"

namespace tc {
namespace {

constexpr std::string_view kRoles = "viewer, presenter or admin";

bool has_control_character(std::string_view s) {
    for (const char c : s) {
        const auto u = static_cast<unsigned char>(c);
        if (u < 0x20 || u == 0x7f)
            return true;
    }
    return false;
}

int hex_value(char c) {
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

std::string openssl_error() {
    const unsigned long e = ERR_get_error();
    if (e == 0)
        return "unknown OpenSSL error";
    char buf[256];
    ERR_error_string_n(e, buf, sizeof buf);
    return buf;
}

}  // namespace

std::string_view to_string(Role role) {
    switch (role) {
        case Role::viewer:
            return "viewer";
        case Role::presenter:
            return "presenter";
        case Role::admin:
            return "admin";
    }
    return "?";
}

std::optional<Role> role_from_string(std::string_view s) {
    for (const Role r : {Role::viewer, Role::presenter, Role::admin}) {
        if (s == to_string(r))
            return r;
    }
    return std::nullopt;
}

bool role_allows(Role have, Role need) {
    return static_cast<int>(have) >= static_cast<int>(need);
}

TokenStore::Digest TokenStore::sha256(std::string_view data) {
    Digest d{};
    unsigned int len = 0;
    if (EVP_Digest(data.data(), data.size(), d.data(), &len, EVP_sha256(), nullptr) != 1 ||
        len != d.size()) {
        // Only on allocation failure inside OpenSSL; there is no safe answer to give.
        std::fprintf(stderr, "SHA-256 failed: %s\n", openssl_error().c_str());
        std::abort();
    }
    return d;
}

std::string TokenStore::sha256_hex(std::string_view data) {
    static constexpr char digits[] = "0123456789abcdef";
    const Digest d = sha256(data);
    std::string out;
    out.reserve(2 * d.size());
    for (const unsigned char c : d) {
        out += digits[c >> 4];
        out += digits[c & 0xf];
    }
    return out;
}

std::expected<TokenStore, std::string> TokenStore::from_json(const nlohmann::json& j) {
    if (!j.is_object())
        return std::unexpected(std::string(
            "the top level must be an object: {\"tokens\": [{\"name\", \"role\", \"token\" or "
            "\"sha256\"}, ...]}"));
    const auto list = j.find("tokens");
    if (list == j.end())
        return std::unexpected(std::string("\"tokens\" is missing"));
    if (!list->is_array())
        return std::unexpected(std::string("\"tokens\" must be an array"));
    if (list->empty())
        return std::unexpected(std::string("\"tokens\" is empty, so no client could authenticate"));

    TokenStore store;
    for (std::size_t i = 0; i < list->size(); ++i) {
        const nlohmann::json& e = (*list)[i];
        std::string where = fmt::format("tokens[{}]", i);
        const auto fail = [&](std::string what) {
            return std::unexpected(fmt::format("{}: {}", where, what));
        };
        if (!e.is_object())
            return fail("must be an object with \"name\", \"role\" and \"token\" or \"sha256\"");

        const auto name = e.find("name");
        if (name == e.end())
            return fail("\"name\" is missing");
        if (!name->is_string() || name->get_ref<const std::string&>().empty())
            return fail("\"name\" must be a non-empty string");
        const std::string& who = name->get_ref<const std::string&>();
        if (has_control_character(who))
            return fail("\"name\" must not contain control characters");
        where += fmt::format(" (\"{}\")", who);

        for (const auto& [key, value] : e.items()) {
            if (key != "name" && key != "role" && key != "token" && key != "sha256" &&
                key != "comment")
                return fail(fmt::format(
                    "unknown field \"{}\" (the fields are name, role, token or sha256, comment)",
                    key));
        }

        const auto role_field = e.find("role");
        if (role_field == e.end())
            return fail(fmt::format("\"role\" is missing ({})", kRoles));
        if (!role_field->is_string())
            return fail(fmt::format("\"role\" must be a string: {}", kRoles));
        const auto role = role_from_string(role_field->get_ref<const std::string&>());
        if (!role)
            return fail(fmt::format("\"role\": unknown role \"{}\" ({})",
                                    role_field->get_ref<const std::string&>(), kRoles));

        const auto token = e.find("token");
        const auto hash = e.find("sha256");
        if (token != e.end() && hash != e.end())
            return fail("give either \"token\" or \"sha256\", not both");
        if (token == e.end() && hash == e.end())
            return fail("neither \"token\" nor \"sha256\" is given");

        Digest digest{};
        if (token != e.end()) {
            if (!token->is_string())
                return fail("\"token\" must be a string");
            const std::string& t = token->get_ref<const std::string&>();
            if (t.size() < kMinTokenLength)
                return fail(fmt::format(
                    "\"token\" is {} characters; at least {} are needed so that it cannot be "
                    "guessed (`tensorcast-server token` makes one)",
                    t.size(), kMinTokenLength));
            if (has_control_character(t) || t.front() == ' ' || t.back() == ' ')
                return fail(
                    "\"token\" has a control character or a leading or trailing space (a "
                    "copy-and-paste slip?)");
            digest = sha256(t);
        } else {
            if (!hash->is_string())
                return fail("\"sha256\" must be a string of 64 hex digits");
            const std::string& h = hash->get_ref<const std::string&>();
            if (h.size() != 2 * digest.size())
                return fail(fmt::format(
                    "\"sha256\" must be 64 hex digits (the SHA-256 of the token), not {} "
                    "characters",
                    h.size()));
            for (std::size_t k = 0; k < digest.size(); ++k) {
                const int hi = hex_value(h[2 * k]), lo = hex_value(h[2 * k + 1]);
                if (hi < 0 || lo < 0)
                    return fail(
                        fmt::format("\"sha256\" has a character that is not a hex digit "
                                    "at position {}",
                                    hi < 0 ? 2 * k : 2 * k + 1));
                digest[k] = static_cast<unsigned char>(hi * 16 + lo);
            }
        }

        for (std::size_t k = 0; k < store.entries_.size(); ++k) {
            const Entry& other = store.entries_[k];
            if (other.who.name == who)
                return fail(fmt::format("the name is also used by tokens[{}]", k));
            if (other.digest == digest)
                return fail(
                    fmt::format("the same token as tokens[{}] (\"{}\"); each client needs "
                                "its own",
                                k, other.who.name));
        }
        store.entries_.push_back({Identity{who, *role}, digest});
    }
    return store;
}

std::expected<TokenStore, std::string> TokenStore::load_file(const std::filesystem::path& path) {
    errno = 0;
    std::ifstream in(path, std::ios::binary);
    if (!in) {
        const int err = errno;
        return std::unexpected(fmt::format("token file {}: cannot open: {}", path.string(),
                                           err ? std::strerror(err) : "unknown error"));
    }
    std::ostringstream text;
    text << in.rdbuf();
    if (in.bad())
        return std::unexpected(fmt::format("token file {}: read failed", path.string()));

    nlohmann::json j;
    try {
        j = nlohmann::json::parse(text.str());
    } catch (const nlohmann::json::parse_error& e) {
        return std::unexpected(
            fmt::format("token file {}: not valid JSON: {}", path.string(), e.what()));
    }
    auto store = from_json(j);
    if (!store)
        return std::unexpected(fmt::format("token file {}: {}", path.string(), store.error()));

    bool clear_tokens = false;
    for (const auto& e : j["tokens"])
        clear_tokens = clear_tokens || e.contains("token");
    std::error_code ec;
    const auto mode = std::filesystem::status(path, ec).permissions();
    using std::filesystem::perms;
    if (clear_tokens && !ec && (mode & (perms::group_read | perms::others_read)) != perms::none)
        log_warn(
            "token file {}: it holds tokens in clear and others than its owner may read it "
            "(chmod 600, or give each token's sha256 instead)",
            path.string());
    return store;
}

std::optional<Identity> TokenStore::authenticate(std::string_view presented) const {
    if (presented.empty())
        return std::nullopt;
    const Digest d = sha256(presented);
    // Every entry is compared, and the match is selected with masks rather than branches, so
    // the time does not depend on where (or whether) the match is. Names are unique and so are
    // digests, so at most one entry matches.
    std::size_t index = 0;
    std::size_t found = 0;
    for (std::size_t i = 0; i < entries_.size(); ++i) {
        const std::size_t eq = static_cast<std::size_t>(
            CRYPTO_memcmp(d.data(), entries_[i].digest.data(), d.size()) == 0);
        const std::size_t mask = std::size_t{0} - eq;
        index |= i & mask;
        found |= eq;
    }
    if (!found)
        return std::nullopt;
    return entries_[index].who;
}

std::vector<Identity> TokenStore::identities() const {
    std::vector<Identity> out;
    out.reserve(entries_.size());
    for (const Entry& e : entries_)
        out.push_back(e.who);
    return out;
}

std::expected<std::string, std::string> generate_token() {
    unsigned char bytes[32];
    if (RAND_bytes(bytes, sizeof bytes) != 1)
        return std::unexpected("no random bytes: " + openssl_error());
    static constexpr char alphabet[] =
        "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_";
    std::string out;
    out.reserve(43);
    std::size_t i = 0;
    for (; i + 3 <= sizeof bytes; i += 3) {
        const unsigned v = (bytes[i] << 16) | (bytes[i + 1] << 8) | bytes[i + 2];
        out += alphabet[(v >> 18) & 63];
        out += alphabet[(v >> 12) & 63];
        out += alphabet[(v >> 6) & 63];
        out += alphabet[v & 63];
    }
    // 32 = 10 * 3 + 2: two bytes left, three characters, no padding.
    const unsigned v = (bytes[i] << 16) | (bytes[i + 1] << 8);
    out += alphabet[(v >> 18) & 63];
    out += alphabet[(v >> 12) & 63];
    out += alphabet[(v >> 6) & 63];
    OPENSSL_cleanse(bytes, sizeof bytes);
    return out;
}

}  // namespace tc
