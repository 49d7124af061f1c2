#pragma once
// TEMPORARY interface copy (replaced by the floorbm branch)
#include <cstdint>
#include <expected>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>
namespace tc {
struct Bookmark {
    std::int64_t id = 0;
    std::string session;
    std::string dataset;
    std::string name;
    std::string scene_json;
    std::string created_by;
    std::int64_t created_at_ms = 0;
};
struct BookmarkQuery {
    std::optional<std::string> session;
    std::optional<std::string> dataset;
    std::size_t limit = 200;
};
class BookmarkStore {
  public:
    static std::expected<std::unique_ptr<BookmarkStore>, std::string> open(const std::string& path);
    ~BookmarkStore();
    const std::string& path() const;
    using SaveDone = std::function<void(std::expected<Bookmark, std::string>)>;
    void save(Bookmark b, SaveDone done);
    using ListDone = std::function<void(std::expected<std::vector<Bookmark>, std::string>)>;
    void list(BookmarkQuery q, ListDone done);
    using GetDone = std::function<void(std::expected<std::optional<Bookmark>, std::string>)>;
    void get(std::int64_t id, GetDone done);
};
}
