#pragma once
// Bookmarks of review sessions: named scene documents, kept in an SQLite database (WAL,
// synchronous=FULL). All database work runs on the store's own thread, in the order it was
// queued; each job's callback runs on that thread when the job is done, so a callback must be
// quick and must not block on the store (the *_sync forms called from a callback run inline).
// A callback that throws is logged and the store carries on.

#include <cstddef>
#include <cstdint>
#include <expected>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

namespace tc {

struct Bookmark {
    std::int64_t id = 0;       // assigned by the store (INTEGER PRIMARY KEY)
    std::string session = {};  // review session id it was saved in
    std::string dataset = {};
    std::string name = {};
    std::string scene_json = {};  // the whole scene document, JSON text
    std::string created_by = {};
    std::int64_t created_at_ms = 0;  // unix time, ms; set by the store when 0

    friend bool operator==(const Bookmark&, const Bookmark&) = default;
};

struct BookmarkQuery {
    std::optional<std::string> session = std::nullopt;
    std::optional<std::string> dataset = std::nullopt;
    std::size_t limit = 200;
};

/// Limits save() checks.
inline constexpr std::size_t kBookmarkNameMaxBytes = 200;
inline constexpr std::size_t kBookmarkSceneMaxBytes = 256 * 1024;

class BookmarkStore {
  public:
    /// Opens or creates the database file (creating parent directories), ":memory:" for one that
    /// keeps nothing. Sets journal_mode=WAL and synchronous=FULL, a busy timeout, creates or
    /// migrates the schema (PRAGMA user_version), and refuses a file that is not a tensorcast
    /// bookmark database or is newer than this code, with a clear message naming the path.
    static std::expected<std::unique_ptr<BookmarkStore>, std::string> open(const std::string& path);
    /// Runs the queued jobs to the end (and those their callbacks queue), then closes. Not from
    /// one of the store's own callbacks.
    ~BookmarkStore();
    BookmarkStore(const BookmarkStore&) = delete;
    BookmarkStore& operator=(const BookmarkStore&) = delete;

    const std::string& path() const;

    using SaveDone = std::function<void(std::expected<Bookmark, std::string>)>;
    /// Queued to the store's own thread; `done` runs there once the transaction has COMMITTED (so
    /// an acknowledgement sent from `done` is durable) or failed; the returned Bookmark has id and
    /// created_at_ms set. Refused (through `done`) when the name is not 1 to 200 bytes, the scene
    /// is over 256 KiB, or the session or dataset is empty.
    void save(Bookmark b, SaveDone done);
    using ListDone = std::function<void(std::expected<std::vector<Bookmark>, std::string>)>;
    /// Matching all given filters, newest first (created_at_ms, then id), at most limit.
    void list(BookmarkQuery q, ListDone done);
    using GetDone = std::function<void(std::expected<std::optional<Bookmark>, std::string>)>;
    void get(std::int64_t id, GetDone done);
    using RemoveDone = std::function<void(std::expected<bool, std::string>)>;  // false: no such id
    void remove(std::int64_t id, RemoveDone done);

    /// Synchronous forms (block until the job ran on the store thread), for tests and start-up.
    /// Called on the store thread (from a callback) they run at once, ahead of the queue.
    std::expected<Bookmark, std::string> save_sync(Bookmark b);
    std::expected<std::vector<Bookmark>, std::string> list_sync(BookmarkQuery q);
    std::expected<std::optional<Bookmark>, std::string> get_sync(std::int64_t id);
    std::expected<bool, std::string> remove_sync(std::int64_t id);
    /// `PRAGMA integrity_check`: "ok", or the problems it found, one per line.
    std::expected<std::string, std::string> integrity_check_sync();

    /// Jobs not yet run.
    std::size_t queued() const;

  private:
    struct Impl;
    explicit BookmarkStore(std::unique_ptr<Impl> impl);
    /// Queues `job` for the store thread.
    void post(std::function<void()> job);
    template <class R>
    R run_sync(std::function<R()> work);

    std::unique_ptr<Impl> impl_;
};

}  // namespace tc
