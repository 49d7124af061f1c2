#pragma once
// What the decoders of messages.cpp and server_messages.cpp share (private to the library).

#include <cmath>
#include <cstdint>
#include <expected>
#include <limits>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <variant>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "tensorcast/protocol/messages.hpp"

namespace tc::protocol::detail {

using nlohmann::json;

/// A decoder's field that is there but not what it must be (guarded() makes it the error).
struct DecodeError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

/// Runs a decoder of a server reply; a field of the wrong type (a json exception) becomes an
/// error instead of taking the client down.
template <class Decode>
auto guarded(Decode decode, const json& j) -> decltype(decode(j)) {
    try {
        return decode(j);
    } catch (const json::exception& e) {
        return std::unexpected(std::string("malformed reply: ") + e.what());
    } catch (const DecodeError& e) {
        return std::unexpected(std::string("malformed reply: ") + e.what());
    }
}

inline std::optional<std::uint64_t> optional_seq(const json& j) {
    auto it = j.find("seq");
    if (it != j.end() && it->is_number_unsigned()) {
        return it->get<std::uint64_t>();
    }
    if (it != j.end() && it->is_number_integer() && it->get<std::int64_t>() >= 0) {
        return static_cast<std::uint64_t>(it->get<std::int64_t>());
    }
    return std::nullopt;
}

inline json place_json(const Place& p) {
    json j = json::object();
    if (p.screen)
        j["screen"] = *p.screen;
    if (p.world)
        j["world"] = *p.world;
    return j;
}

/// A T from a JSON number that holds an integer in T's range (a float, a negative number for
/// an unsigned T or a huge number has no T value: get<T>() would be undefined behaviour);
/// nothing otherwise.
template <class T>
std::optional<T> integer_from(const json& v) {
    if (v.is_number_unsigned()) {
        const auto u = v.get<std::uint64_t>();
        if (std::in_range<T>(u))
            return static_cast<T>(u);
        return std::nullopt;
    }
    if (v.is_number_integer()) {
        const auto i = v.get<std::int64_t>();
        if (std::in_range<T>(i))
            return static_cast<T>(i);
        return std::nullopt;
    }
    if (v.is_number_float()) {
        // [min, 2^digits): both bounds are exact doubles, and every integral double in them
        // converts exactly.
        const double d = v.get<double>();
        const double lo = static_cast<double>(std::numeric_limits<T>::min());
        const double hi = std::ldexp(1.0, std::numeric_limits<T>::digits);
        if (std::isfinite(d) && d == std::floor(d) && d >= lo && d < hi)
            return static_cast<T>(d);
    }
    return std::nullopt;
}

/// The integer at `key` of the object `o`: `fallback` when absent; an integer in T's range
/// otherwise, or a DecodeError naming `where`.`key`.
template <class T>
T integer_or(const json& o, const char* key, T fallback, std::string_view where) {
    const auto it = o.find(key);
    if (it == o.end())
        return fallback;
    if (auto v = integer_from<T>(*it))
        return *v;
    throw DecodeError(fmt::format("{}.{} must be an integer from {} to {}", where, key,
                                  std::numeric_limits<T>::min(), std::numeric_limits<T>::max()));
}

/// The `seq` of whichever message a variant holds (nothing for one without a seq member).
template <class Variant>
std::optional<std::uint64_t> seq_in(const Variant& v) {
    return std::visit(
        [](const auto& m) -> std::optional<std::uint64_t> {
            if constexpr (requires { m.seq; })
                return m.seq;
            else
                return std::nullopt;
        },
        v);
}

}  // namespace tc::protocol::detail
