#pragma once
// Bookmarks of review sessions: named scene documents, kept in an SQLite database (WAL,
// synchronous=FULL). All database work runs on the store's own thread, in the order it was
// queued; each job's callback runs on that thread when the job is done, so a callback must be
// quick and must not block on the store (the *_sync forms called from a callback run inline).
// A callback that throws is logged and the store carries on.
//
// Faults of the database (a full disk, a file made unwritable or I/O errors) fail the save at
// hand (BookmarkErrorKind::storage) and roll it back; what was committed before stays, reads go
// on, and the next save tries again. A database file removed or replaced while the store runs
// (its writes would go to an unlinked inode, lost at the next start) makes every later save
// fail until a restart, and its contents are first copied to PATH.rescued-<unix ms>.

#include <chrono>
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

/// Quotas and the save rate, checked by save() and save_sync(); 0 means none. A user is the
/// bookmark's created_by (the token's name; on an open server everyone is "anonymous", one
/// user). The counts are taken from the database (indexed) in the save's own transaction, so
/// they hold across restarts and for other processes sharing the file; the rate is per store
/// (in memory) and starts full.
struct BookmarkLimits {
    std::size_t per_user = 0;     // bookmarks kept per created_by, all sessions together
    std::size_t per_session = 0;  // bookmarks kept per session, all users together
    double rate_per_s = 0;        // saves per second per created_by, sustained (0: no limit)
    double burst = 0;             // saves at once beyond the rate (at least 1 when rate is set)
    /// A cap on the database's size (PRAGMA max_page_count; the WAL not counted): a save
    /// beyond it fails as on a full disk (storage).
    std::uint64_t max_db_bytes = 0;

    /// tensorcast-server serve's defaults (its --bookmarks-per-user and the like).
    static BookmarkLimits server_defaults() { return {1000, 500, 1.0, 10.0, 0}; }
};

enum class BookmarkErrorKind {
    invalid,  // the bookmark itself: name, scene size, empty session or dataset
    limit,    // BookmarkLimits::per_user or per_session reached
    rate,     // the user saves faster than BookmarkLimits::rate_per_s
    storage,  // the database failed: full, unwritable, removed, an I/O error
};
/// Why a save failed; `message` names the limit and its value, or the database's error.
struct BookmarkError {
    BookmarkErrorKind kind = BookmarkErrorKind::storage;
    std::string message = {};
    std::chrono::milliseconds retry_after{0};  // rate: when the next save would be allowed
};

class BookmarkStore {
  public:
    /// Opens or creates the database file (creating parent directories), ":memory:" for one that
    /// keeps nothing. Sets journal_mode=WAL and synchronous=FULL, a busy timeout, creates or
    /// migrates the schema (PRAGMA user_version), and refuses a file that is not a tensorcast
    /// bookmark database or is newer than this code, with a clear message naming the path.
    /// `limits`: see BookmarkLimits (the default is none).
    static std::expected<std::unique_ptr<BookmarkStore>, std::string> open(
        const std::string& path, BookmarkLimits limits = {});
    /// Runs the queued jobs to the end (and those their callbacks queue), then closes. Not from
    /// one of the store's own callbacks.
    ~BookmarkStore();
    BookmarkStore(const BookmarkStore&) = delete;
    BookmarkStore& operator=(const BookmarkStore&) = delete;

    const std::string& path() const;
    const BookmarkLimits& limits() const;

    using SaveDone = std::function<void(std::expected<Bookmark, BookmarkError>)>;
    /// Queued to the store's own thread; `done` runs there once the transaction has COMMITTED (so
    /// an acknowledgement sent from `done` is durable) or failed; the returned Bookmark has id and
    /// created_at_ms set. Refused (through `done`, in queue order) when the name is not 1 to 200
    /// bytes, the scene is over 256 KiB, or the session or dataset is empty (invalid); when the
    /// user is over the rate (rate: checked here, on the caller's thread, before anything is
    /// queued for the database); when the user or the session already has its quota (limit).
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
    std::expected<Bookmark, BookmarkError> save_sync(Bookmark b);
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
    /// Takes one save from `user`'s rate; the refusal when there is none.
    std::optional<BookmarkError> take_rate(const std::string& user);
    template <class R>
    R run_sync(std::function<R()> work);

    std::unique_ptr<Impl> impl_;
};

}  // namespace tc
