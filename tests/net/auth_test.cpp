#include "net/auth.hpp"

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <set>

#include "core/log.hpp"

namespace tc {
namespace {

using nlohmann::json;

const std::string tok_a = "correct-horse-battery-staple";
const std::string tok_b = "0123456789abcdef";  // exactly the minimum length

std::string error_of(const json& j) {
    auto s = TokenStore::from_json(j);
    if (s)
        return "<loaded>";
    return s.error();
}

json one(json entry) {
    return json{{"tokens", json::array({std::move(entry)})}};
}

std::filesystem::path temp_file(const std::string& name, const std::string& text) {
    const auto dir =
        std::filesystem::temp_directory_path() / ("tc_auth_test_" + std::to_string(::getpid()));
    std::filesystem::create_directories(dir);
    const auto p = dir / name;
    std::ofstream(p, std::ios::binary | std::ios::trunc) << text;
    return p;
}

TEST(Role, OrderAndNames) {
    for (const Role r : {Role::viewer, Role::presenter, Role::admin})
        EXPECT_EQ(role_from_string(to_string(r)), r);
    EXPECT_EQ(to_string(Role::presenter), "presenter");
    EXPECT_EQ(role_from_string("Admin"), std::nullopt);
    EXPECT_EQ(role_from_string(""), std::nullopt);
    EXPECT_EQ(role_from_string("root"), std::nullopt);

    EXPECT_TRUE(role_allows(Role::admin, Role::admin));
    EXPECT_TRUE(role_allows(Role::admin, Role::presenter));
    EXPECT_TRUE(role_allows(Role::admin, Role::viewer));
    EXPECT_TRUE(role_allows(Role::presenter, Role::presenter));
    EXPECT_TRUE(role_allows(Role::presenter, Role::viewer));
    EXPECT_FALSE(role_allows(Role::presenter, Role::admin));
    EXPECT_TRUE(role_allows(Role::viewer, Role::viewer));
    EXPECT_FALSE(role_allows(Role::viewer, Role::presenter));
    EXPECT_FALSE(role_allows(Role::viewer, Role::admin));
}

TEST(Sha256, KnownVectors) {
    EXPECT_EQ(TokenStore::sha256_hex(""),
              "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
    EXPECT_EQ(TokenStore::sha256_hex("abc"),
              "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    EXPECT_EQ(TokenStore::sha256_hex(std::string_view("a\0b", 3)),
              TokenStore::sha256_hex(std::string("a\0b", 3)));
    EXPECT_NE(TokenStore::sha256_hex(std::string_view("a\0b", 3)), TokenStore::sha256_hex("a"));
}

TEST(TokenStore, AuthenticatesByTokenOrDigest) {
    const json j = {
        {"tokens",
         {{{"name", "dr-lee"}, {"role", "presenter"}, {"token", tok_a}},
          {{"name", "ops"}, {"role", "admin"}, {"sha256", TokenStore::sha256_hex(tok_b)}},
          {{"name", "wall"},
           {"role", "viewer"},
           {"comment", "the lobby screen"},
           // Upper-case hex is accepted too.
           {"sha256", [] {
                std::string h = TokenStore::sha256_hex("lobby-display-token-1");
                for (auto& c : h)
                    c = static_cast<char>(std::toupper(static_cast<unsigned char>(c)));
                return h;
            }()}}}}};
    auto store = TokenStore::from_json(j);
    ASSERT_TRUE(store) << store.error();
    EXPECT_EQ(store->size(), 3u);
    EXPECT_EQ(store->authenticate(tok_a), (Identity{"dr-lee", Role::presenter}));
    EXPECT_EQ(store->authenticate(tok_b), (Identity{"ops", Role::admin}));
    EXPECT_EQ(store->authenticate("lobby-display-token-1"), (Identity{"wall", Role::viewer}));
    EXPECT_EQ(store->authenticate(""), std::nullopt);
    EXPECT_EQ(store->authenticate(tok_a.substr(0, tok_a.size() - 1)), std::nullopt);
    EXPECT_EQ(store->authenticate(tok_a + "x"), std::nullopt);
    EXPECT_EQ(store->authenticate(TokenStore::sha256_hex(tok_b)), std::nullopt);  // not the digest
    EXPECT_EQ(store->identities(),
              (std::vector<Identity>{
                  {"dr-lee", Role::presenter}, {"ops", Role::admin}, {"wall", Role::viewer}}));
}

TEST(TokenStore, EveryPositionMatches) {
    // The branch-free selection picks the right entry wherever it is, including the first.
    json list = json::array();
    for (int i = 0; i < 20; ++i)
        list.push_back({{"name", "client-" + std::to_string(i)},
                        {"role", i % 2 ? "viewer" : "admin"},
                        {"token", "token-number-" + std::to_string(1000 + i)}});
    auto store = TokenStore::from_json({{"tokens", list}});
    ASSERT_TRUE(store) << store.error();
    for (int i = 0; i < 20; ++i) {
        const auto who = store->authenticate("token-number-" + std::to_string(1000 + i));
        ASSERT_TRUE(who) << i;
        EXPECT_EQ(who->name, "client-" + std::to_string(i));
        EXPECT_EQ(who->role, i % 2 ? Role::viewer : Role::admin);
    }
    EXPECT_EQ(store->authenticate("token-number-0999"), std::nullopt);
}

TEST(TokenStore, ErrorsNameTheEntryAndField) {
    const auto has = [](const std::string& error, std::initializer_list<const char*> parts) {
        for (const char* p : parts) {
            if (error.find(p) == std::string::npos)
                return ::testing::AssertionFailure() << "\"" << p << "\" not in: " << error;
        }
        return ::testing::AssertionSuccess();
    };
    EXPECT_TRUE(has(error_of(json::array()), {"top level must be an object"}));
    EXPECT_TRUE(has(error_of(json::object()), {"\"tokens\" is missing"}));
    EXPECT_TRUE(has(error_of({{"tokens", 3}}), {"\"tokens\" must be an array"}));
    EXPECT_TRUE(has(error_of({{"tokens", json::array()}}), {"empty", "no client could"}));
    EXPECT_TRUE(has(error_of({{"tokens", {1}}}), {"tokens[0]", "must be an object"}));
    EXPECT_TRUE(has(error_of(one({{"role", "admin"}, {"token", tok_a}})),
                    {"tokens[0]: \"name\" is missing"}));
    EXPECT_TRUE(has(error_of(one({{"name", ""}, {"role", "admin"}, {"token", tok_a}})),
                    {"tokens[0]", "\"name\" must be a non-empty string"}));
    EXPECT_TRUE(has(error_of(one({{"name", 5}, {"role", "admin"}, {"token", tok_a}})),
                    {"\"name\" must be a non-empty string"}));
    EXPECT_TRUE(has(error_of(one({{"name", "a\nb"}, {"role", "admin"}, {"token", tok_a}})),
                    {"control characters"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"token", tok_a}})),
                    {"tokens[0] (\"x\"): \"role\" is missing", "viewer, presenter or admin"}));
    EXPECT_TRUE(
        has(error_of(one({{"name", "x"}, {"role", "root"}, {"token", tok_a}})),
            {"tokens[0] (\"x\"): \"role\": unknown role \"root\"", "viewer, presenter or admin"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", 2}, {"token", tok_a}})),
                    {"\"role\" must be a string"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"},
                                  {"role", "viewer"},
                                  {"token", tok_a},
                                  {"sha256", TokenStore::sha256_hex(tok_a)}})),
                    {"tokens[0] (\"x\")", "either \"token\" or \"sha256\", not both"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}})),
                    {"tokens[0] (\"x\")", "neither \"token\" nor \"sha256\""}));
    EXPECT_TRUE(
        has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"token", "short-token"}})),
            {"tokens[0] (\"x\"): \"token\" is 11 characters", "at least 16", "cannot be guessed"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"token", 12345}})),
                    {"\"token\" must be a string"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"token", tok_a + "\n"}})),
                    {"\"token\" has a control character"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"token", " " + tok_a}})),
                    {"leading or trailing space"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"sha256", "abcd"}})),
                    {"tokens[0] (\"x\"): \"sha256\" must be 64 hex digits", "not 4 characters"}));
    std::string bad_hex = TokenStore::sha256_hex(tok_a);
    bad_hex[10] = 'g';
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"sha256", bad_hex}})),
                    {"\"sha256\" has a character that is not a hex digit at position 10"}));
    EXPECT_TRUE(has(error_of(one({{"name", "x"}, {"role", "viewer"}, {"sha256", 1}})),
                    {"\"sha256\" must be a string"}));
    EXPECT_TRUE(has(
        error_of(one({{"name", "x"}, {"role", "viewer"}, {"token", tok_a}, {"sha-256", "typo"}})),
        {"tokens[0] (\"x\"): unknown field \"sha-256\""}));

    const json dup_name = {{"tokens",
                            {{{"name", "a"}, {"role", "viewer"}, {"token", tok_a}},
                             {{"name", "a"}, {"role", "viewer"}, {"token", tok_b}}}}};
    EXPECT_TRUE(has(error_of(dup_name), {"tokens[1] (\"a\"): the name is also used by tokens[0]"}));
    // The same token, once in clear and once as its digest.
    const json dup_token = {
        {"tokens",
         {{{"name", "a"}, {"role", "viewer"}, {"token", tok_a}},
          {{"name", "b"}, {"role", "admin"}, {"token", tok_b}},
          {{"name", "c"}, {"role", "admin"}, {"sha256", TokenStore::sha256_hex(tok_a)}}}}};
    EXPECT_TRUE(
        has(error_of(dup_token), {"tokens[2] (\"c\"): the same token as tokens[0] (\"a\")"}));
}

TEST(TokenStore, LoadFile) {
    const std::string text = R"({"tokens":[{"name":"ops","role":"admin","sha256":")" +
                             TokenStore::sha256_hex(tok_a) + R"("}]})";
    const auto path = temp_file("tokens.json", text);
    auto store = TokenStore::load_file(path);
    ASSERT_TRUE(store) << store.error();
    EXPECT_EQ(store->authenticate(tok_a), (Identity{"ops", Role::admin}));

    const auto missing = TokenStore::load_file(path.parent_path() / "nope.json");
    ASSERT_FALSE(missing);
    EXPECT_NE(missing.error().find("nope.json"), std::string::npos) << missing.error();
    EXPECT_NE(missing.error().find("No such file"), std::string::npos) << missing.error();

    const auto bad = TokenStore::load_file(temp_file("bad.json", R"({"tokens": [)"));
    ASSERT_FALSE(bad);
    EXPECT_NE(bad.error().find("bad.json: not valid JSON"), std::string::npos) << bad.error();

    const auto invalid = TokenStore::load_file(temp_file("invalid.json", R"({"tokens": []})"));
    ASSERT_FALSE(invalid);
    EXPECT_NE(invalid.error().find("invalid.json: \"tokens\" is empty"), std::string::npos)
        << invalid.error();
    std::filesystem::remove_all(path.parent_path());
}

TEST(TokenStore, WarnsAboutAReadableFileWithTokensInClear) {
    std::vector<std::string> lines;
    set_log_sink([&](std::string_view l) { lines.emplace_back(l); });
    const auto path = temp_file(
        "clear.json", R"({"tokens":[{"name":"a","role":"viewer","token":")" + tok_a + R"("}]})");
    ::chmod(path.c_str(), 0644);
    ASSERT_TRUE(TokenStore::load_file(path));
    ASSERT_EQ(lines.size(), 1u);
    EXPECT_NE(lines[0].find("holds tokens in clear"), std::string::npos) << lines[0];
    ::chmod(path.c_str(), 0600);
    ASSERT_TRUE(TokenStore::load_file(path));
    EXPECT_EQ(lines.size(), 1u);
    set_log_sink({});
    std::filesystem::remove_all(path.parent_path());
}

TEST(GenerateToken, RandomBase64Url) {
    std::set<std::string> seen;
    for (int i = 0; i < 50; ++i) {
        const auto t = generate_token();
        ASSERT_TRUE(t) << t.error();
        EXPECT_EQ(t->size(), 43u);  // 32 bytes, unpadded
        EXPECT_EQ(t->find_first_not_of("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"
                                       "0123456789-_"),
                  std::string::npos)
            << *t;
        seen.insert(*t);
    }
    EXPECT_EQ(seen.size(), 50u);
    // The last character holds 4 bits of data and 2 zero bits: one of 16 letters.
    for (const auto& t : seen)
        EXPECT_NE(std::string("AEIMQUYcgkosw048").find(t.back()), std::string::npos) << t;
    // A generated token is good for a token file.
    auto store =
        TokenStore::from_json(one({{"name", "x"}, {"role", "viewer"}, {"token", *seen.begin()}}));
    ASSERT_TRUE(store) << store.error();
    EXPECT_TRUE(store->authenticate(*seen.begin()));
}

}  // namespace
}  // namespace tc
