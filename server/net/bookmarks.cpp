#include "net/bookmarks.hpp"

#include <fmt/format.h>
#include <sqlite3.h>

#include <algorithm>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <exception>
#include <filesystem>
#include <future>
#include <iterator>
#include <limits>
#include <mutex>
#include <string_view>
#include <system_error>
#include <thread>
#include <type_traits>
#include <unordered_map>
#include <utility>

#include "core/log.hpp"
#include "core/work_queue.hpp"
#include "net/rate_limit.hpp"

namespace tc {
namespace {

/// PRAGMA application_id of a tensorcast bookmark database: "TCBM".
constexpr std::int64_t kApplicationId = 0x5443424D;

constexpr int kBusyTimeoutMs = 5000;

/// Schema migrations: kMigrations[v] takes a database at user_version v to v + 1 (and sets
/// user_version). Each runs inside the open's transaction. Append, never edit.
constexpr const char* kMigrations[] = {
    // 0 -> 1: the bookmarks table. AUTOINCREMENT: ids only ever increase, even after a delete.
    "PRAGMA application_id = 1413694029;"  // kApplicationId (a PRAGMA takes no parameters)
    "CREATE TABLE bookmarks ("
    "  id INTEGER PRIMARY KEY AUTOINCREMENT,"
    "  session TEXT NOT NULL,"
    "  dataset TEXT NOT NULL,"
    "  name TEXT NOT NULL,"
    "  scene_json TEXT NOT NULL,"
    "  created_by TEXT NOT NULL,"
    "  created_at_ms INTEGER NOT NULL);"
    // Newest first, per filter: (key, created_at_ms) indexes end in the rowid (id).
    "CREATE INDEX bookmarks_by_time ON bookmarks (created_at_ms);"
    "CREATE INDEX bookmarks_by_session ON bookmarks (session, created_at_ms);"
    "CREATE INDEX bookmarks_by_dataset ON bookmarks (dataset, created_at_ms);"
    "PRAGMA user_version = 1;",
    // 1 -> 2: the per-user quota counts a user's bookmarks at every save.
    "CREATE INDEX bookmarks_by_creator ON bookmarks (created_by);"
    "PRAGMA user_version = 2;",
};
constexpr std::int64_t kSchemaVersion = std::size(kMigrations);

constexpr const char* kColumns =
    "SELECT id, session, dataset, name, scene_json, created_by, created_at_ms FROM bookmarks ";

struct DbClose {
    void operator()(sqlite3* db) const { sqlite3_close_v2(db); }
};
using Db = std::unique_ptr<sqlite3, DbClose>;

struct StmtFinalize {
    void operator()(sqlite3_stmt* s) const { sqlite3_finalize(s); }
};
using Stmt = std::unique_ptr<sqlite3_stmt, StmtFinalize>;

/// Resets a statement and clears its bindings when a use of it ends, however it ends.
class StmtUse {
  public:
    explicit StmtUse(sqlite3_stmt* s) : s_(s) {}
    ~StmtUse() {
        sqlite3_reset(s_);
        sqlite3_clear_bindings(s_);
    }
    StmtUse(const StmtUse&) = delete;
    StmtUse& operator=(const StmtUse&) = delete;

  private:
    sqlite3_stmt* s_;
};

std::string column_text(sqlite3_stmt* s, int col) {
    const unsigned char* t = sqlite3_column_text(s, col);
    const int n = sqlite3_column_bytes(s, col);
    if (t == nullptr || n <= 0)
        return {};
    return std::string(reinterpret_cast<const char*>(t), static_cast<std::size_t>(n));
}

Bookmark read_row(sqlite3_stmt* s) {
    Bookmark b;
    b.id = sqlite3_column_int64(s, 0);
    b.session = column_text(s, 1);
    b.dataset = column_text(s, 2);
    b.name = column_text(s, 3);
    b.scene_json = column_text(s, 4);
    b.created_by = column_text(s, 5);
    b.created_at_ms = sqlite3_column_int64(s, 6);
    return b;
}

std::int64_t now_ms() {
    return std::chrono::duration_cast<std::chrono::milliseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
}

/// Users' save rates kept in memory before the full buckets (the same as none) are dropped.
constexpr std::size_t kMaxRateBuckets = 4096;

BookmarkError storage_error(std::string message) {
    return BookmarkError{BookmarkErrorKind::storage, std::move(message), {}};
}

/// A job's error from an exception's text: a storage error for a save.
template <class E>
E error_from(std::string message) {
    if constexpr (std::is_same_v<E, BookmarkError>)
        return storage_error(std::move(message));
    else
        return message;
}

std::expected<void, std::string> validate(const Bookmark& b) {
    if (b.name.empty())
        return std::unexpected(std::string("bookmark name is empty"));
    if (b.name.size() > kBookmarkNameMaxBytes)
        return std::unexpected(fmt::format("bookmark name is {} bytes, more than the {} allowed",
                                           b.name.size(), kBookmarkNameMaxBytes));
    if (b.scene_json.size() > kBookmarkSceneMaxBytes)
        return std::unexpected(fmt::format("bookmark scene is {} bytes, more than the {} allowed",
                                           b.scene_json.size(), kBookmarkSceneMaxBytes));
    if (b.session.empty())
        return std::unexpected(std::string("bookmark session is empty"));
    if (b.dataset.empty())
        return std::unexpected(std::string("bookmark dataset is empty"));
    return {};
}

}  // namespace

struct BookmarkStore::Impl {
    std::string path;
    BookmarkLimits limits;
    Db db;  // declared before the statements, so that they are finalized first
    Stmt begin, commit, rollback, insert, select_id, delete_id, integrity;
    Stmt list_all, list_session, list_dataset, list_both;
    Stmt count_user, count_session;

    /// The users' save rates (BookmarkLimits::rate_per_s), taken on the callers' threads.
    std::mutex rate_mutex;
    std::unordered_map<std::string, TokenBucket> rates;

    /// Set (on the store thread) once the file at `path` is no longer the one the connection
    /// writes: every later save is refused with `gone_message`.
    bool file_gone = false;
    std::string gone_message;

    /// The store's thread: every save, list and get, in order; at stop the queued jobs run
    /// first.
    std::unique_ptr<WorkQueue> queue;
    /// The store was destroyed from one of its own callbacks: the worker frees this at its end.
    bool delete_on_exit = false;

    bool on_store_thread() const { return queue->on_worker_thread(); }

    int last_error = SQLITE_OK;  // the extended result code fail() last reported

    /// "bookmark store PATH: WHAT: sqlite's message (code N)".
    std::string fail(std::string_view what) {
        last_error = sqlite3_extended_errcode(db.get());
        return fmt::format("bookmark store {}: {}: {} (code {})", path, what,
                           sqlite3_errmsg(db.get()), sqlite3_extended_errcode(db.get()));
    }

    std::expected<Stmt, std::string> prepare(const std::string& sql) {
        sqlite3_stmt* s = nullptr;
        const int rc =
            sqlite3_prepare_v3(db.get(), sql.c_str(), -1, SQLITE_PREPARE_PERSISTENT, &s, nullptr);
        Stmt owned(s);
        if (rc != SQLITE_OK)
            return std::unexpected(fail(fmt::format("cannot prepare \"{}\"", sql)));
        return owned;
    }

    /// Runs a statement that returns no rows (or whose rows do not matter).
    std::expected<void, std::string> exec(sqlite3_stmt* s, std::string_view what) {
        StmtUse use(s);
        int rc = 0;
        while ((rc = sqlite3_step(s)) == SQLITE_ROW) {
        }
        if (rc != SQLITE_DONE)
            return std::unexpected(fail(what));
        return {};
    }

    /// Runs constant SQL (possibly several statements) at open.
    std::expected<void, std::string> exec_script(const char* sql, std::string_view what) {
        if (sqlite3_exec(db.get(), sql, nullptr, nullptr, nullptr) != SQLITE_OK)
            return std::unexpected(fail(what));
        return {};
    }

    /// A one-row, one-column query (a PRAGMA) at open.
    std::expected<std::int64_t, std::string> query_int(const char* sql) {
        auto s = prepare(sql);
        if (!s)
            return std::unexpected(s.error());
        if (sqlite3_step(s->get()) != SQLITE_ROW)
            return std::unexpected(fail(sql));
        return sqlite3_column_int64(s->get(), 0);
    }

    std::expected<void, std::string> bind_text(sqlite3_stmt* s, int i, const std::string& v) {
        if (sqlite3_bind_text64(s, i, v.data(), v.size(), SQLITE_STATIC, SQLITE_UTF8) != SQLITE_OK)
            return std::unexpected(fail(fmt::format("cannot bind parameter {}", i)));
        return {};
    }
    std::expected<void, std::string> bind_int(sqlite3_stmt* s, int i, std::int64_t v) {
        if (sqlite3_bind_int64(s, i, v) != SQLITE_OK)
            return std::unexpected(fail(fmt::format("cannot bind parameter {}", i)));
        return {};
    }

    /// Checks what the file is and creates or migrates the schema; see BookmarkStore::open.
    std::expected<void, std::string> set_up() {
        sqlite3_extended_result_codes(db.get(), 1);
        if (sqlite3_busy_timeout(db.get(), kBusyTimeoutMs) != SQLITE_OK)
            return std::unexpected(fail("cannot set the busy timeout"));
        // What the file is, before anything is written to it.
        if (auto ok = check_identity(); !ok)
            return ok;
        auto mode = prepare("PRAGMA journal_mode = WAL");
        if (!mode)
            return std::unexpected(mode.error());
        if (sqlite3_step(mode->get()) != SQLITE_ROW)
            return std::unexpected(fail("cannot set journal_mode=WAL"));
        const std::string got = column_text(mode->get(), 0);
        mode->reset();
        if (got != "wal" && path != ":memory:")
            log_warn("bookmark store {}: journal_mode is {}, not wal", path, got);
        if (auto ok = exec_script("PRAGMA synchronous = FULL", "cannot set synchronous=FULL"); !ok)
            return ok;
        if (limits.max_db_bytes > 0) {
            if (auto ok = cap_size(); !ok)
                return ok;
        }
        // Create or migrate under a write lock, so that two processes opening one new file do
        // not both create the schema.
        if (auto ok = exec_script("BEGIN IMMEDIATE", "cannot begin the schema transaction"); !ok)
            return ok;
        auto ok = migrate();
        if (ok)
            ok = exec_script("COMMIT", "cannot commit the schema");
        if (!ok && !sqlite3_get_autocommit(db.get()))
            sqlite3_exec(db.get(), "ROLLBACK", nullptr, nullptr, nullptr);  // keep the first error
        return ok;
    }

    /// PRAGMA max_page_count from BookmarkLimits::max_db_bytes (per connection, not stored).
    std::expected<void, std::string> cap_size() {
        auto page = query_int("PRAGMA page_size");
        if (!page)
            return std::unexpected(page.error());
        const auto pages = std::max<std::uint64_t>(
            1, limits.max_db_bytes / static_cast<std::uint64_t>(std::max<std::int64_t>(*page, 1)));
        const std::string sql = fmt::format("PRAGMA max_page_count = {}", pages);
        auto got = query_int(sql.c_str());
        if (!got)
            return std::unexpected(got.error());
        if (static_cast<std::uint64_t>(*got) > pages)
            log_warn(
                "bookmark store {}: the database has {} pages of {} bytes, more than the cap "
                "of {} bytes: saves that need a new page fail as on a full disk",
                path, *got, *page, limits.max_db_bytes);
        return {};
    }

    std::expected<void, std::string> check_identity() {
        auto app = query_int("PRAGMA application_id");
        if (!app) {
            if ((last_error & 0xff) == SQLITE_NOTADB)
                return std::unexpected(
                    fmt::format("bookmark store {}: not a tensorcast bookmark database ({})", path,
                                sqlite3_errmsg(db.get())));
            return std::unexpected(app.error());
        }
        auto version = query_int("PRAGMA user_version");
        if (!version)
            return std::unexpected(version.error());
        auto objects = query_int("SELECT count(*) FROM sqlite_schema");
        if (!objects)
            return std::unexpected(objects.error());
        const bool empty = *app == 0 && *version == 0 && *objects == 0;
        if (*app != kApplicationId && !empty)
            return std::unexpected(fmt::format(
                "bookmark store {}: not a tensorcast bookmark database (application_id {}, "
                "user_version {}, {} schema objects)",
                path, *app, *version, *objects));
        if (*version > kSchemaVersion)
            return std::unexpected(fmt::format(
                "bookmark store {}: the database is at schema version {}, newer than this "
                "server's {}; use a newer tensorcast-server",
                path, *version, kSchemaVersion));
        if (*version < 0)
            return std::unexpected(
                fmt::format("bookmark store {}: the database has an invalid schema version {}",
                            path, *version));
        return {};
    }

    std::expected<void, std::string> migrate() {
        // Again inside the transaction: another process may have got there first.
        if (auto ok = check_identity(); !ok)
            return ok;
        auto version = query_int("PRAGMA user_version");
        if (!version)
            return std::unexpected(version.error());
        for (std::int64_t v = *version; v < kSchemaVersion; ++v) {
            const std::string what =
                fmt::format("cannot migrate the schema from version {} to {}", v, v + 1);
            if (auto ok = exec_script(kMigrations[v], what); !ok)
                return ok;
            log_info("bookmark store {}: schema {} version {}", path,
                     v == 0 ? "created at" : "migrated to", v + 1);
        }
        return {};
    }

    std::expected<void, std::string> prepare_all() {
        const std::string order = "ORDER BY created_at_ms DESC, id DESC LIMIT ?1";
        const std::pair<Stmt*, std::string> all[] = {
            {&begin, "BEGIN IMMEDIATE"},
            {&commit, "COMMIT"},
            {&rollback, "ROLLBACK"},
            {&insert,
             "INSERT INTO bookmarks (session, dataset, name, scene_json, created_by, "
             "created_at_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6)"},
            {&select_id, std::string(kColumns) + "WHERE id = ?1"},
            {&delete_id, "DELETE FROM bookmarks WHERE id = ?1"},
            {&integrity, "PRAGMA integrity_check"},
            {&list_all, kColumns + order},
            {&list_session, kColumns + ("WHERE session = ?2 " + order)},
            {&list_dataset, kColumns + ("WHERE dataset = ?3 " + order)},
            {&list_both, kColumns + ("WHERE session = ?2 AND dataset = ?3 " + order)},
            // Index-only counts (bookmarks_by_creator, bookmarks_by_session).
            {&count_user, "SELECT count(*) FROM bookmarks WHERE created_by = ?1"},
            {&count_session, "SELECT count(*) FROM bookmarks WHERE session = ?1"},
        };
        for (const auto& [stmt, sql] : all) {
            auto s = prepare(sql);
            if (!s)
                return std::unexpected(s.error());
            *stmt = std::move(*s);
        }
        return {};
    }

    /// Notices, once, that the file at `path` is no longer the one this connection writes
    /// (removed, or another file renamed over it): what it writes from then on would be lost at
    /// the next start, so saves are refused from then on, and what it holds is first copied to
    /// PATH.rescued-<unix ms>. One stat(2) (SQLITE_FCNTL_HAS_MOVED); nothing for ":memory:".
    void check_file() {
        if (file_gone)
            return;
        int moved = 0;
        if (sqlite3_file_control(db.get(), "main", SQLITE_FCNTL_HAS_MOVED, &moved) != SQLITE_OK ||
            moved == 0)
            return;
        file_gone = true;
        const std::string rescue = fmt::format("{}.rescued-{}", path, now_ms());
        gone_message = fmt::format(
            "bookmark store {}: the database file was removed or replaced while the server ran; "
            "saves are refused until the server restarts ({})",
            path, rescue_to(rescue));
        log_error("{}", gone_message);
        // The WAL still has its name, PATH-wal, and sqlite does not checkpoint a moved file at
        // close: left as it is, its frames would be replayed into whatever file is at PATH at
        // the next start (a new empty one, or the replacement), mixing two databases. Emptied
        // into the file this connection has open, it is harmless.
        sqlite3_stmt* raw = nullptr;
        if (sqlite3_prepare_v2(db.get(), "PRAGMA wal_checkpoint(TRUNCATE)", -1, &raw, nullptr) ==
            SQLITE_OK) {
            Stmt ckpt(raw);
            const int rc = sqlite3_step(ckpt.get());
            if (rc != SQLITE_ROW && rc != SQLITE_DONE)
                log_error("{}", fail("cannot empty the WAL of the removed file"));
            else if (rc == SQLITE_ROW && sqlite3_column_int(ckpt.get(), 0) != 0)
                log_error(
                    "bookmark store {}: the WAL of the removed file could not be emptied "
                    "(busy); remove {}-wal before the next start",
                    path, path);
        }
    }

    /// Copies the database as this connection sees it to a new file `to` (VACUUM INTO, which
    /// never overwrites); says what it did.
    std::string rescue_to(const std::string& to) {
        std::error_code ec;
        const std::filesystem::path parent = std::filesystem::path(to).parent_path();
        if (!parent.empty())
            std::filesystem::create_directories(parent, ec);
        auto s = prepare("VACUUM INTO ?1");
        if (!s)
            return fmt::format("copying its bookmarks to {} failed: {}", to, s.error());
        if (auto ok = bind_text(s->get(), 1, to); !ok)
            return fmt::format("copying its bookmarks to {} failed: {}", to, ok.error());
        if (auto ok = exec(s->get(), "cannot copy the database"); !ok)
            return fmt::format("copying its bookmarks to {} failed: {}", to, ok.error());
        return fmt::format("the bookmarks it held were copied to {}", to);
    }

    /// count(*) of `s` with ?1 bound to `key`.
    std::expected<std::int64_t, std::string> count(sqlite3_stmt* s, const std::string& key) {
        StmtUse use(s);
        if (auto ok = bind_text(s, 1, key); !ok)
            return std::unexpected(ok.error());
        if (sqlite3_step(s) != SQLITE_ROW)
            return std::unexpected(fail("cannot count bookmarks"));
        return sqlite3_column_int64(s, 0);
    }

    /// The per-user and per-session quotas, inside the save's transaction.
    std::expected<void, BookmarkError> check_quota(const Bookmark& b) {
        const struct {
            std::size_t limit;
            sqlite3_stmt* stmt;
            const std::string& key;
            const char* of;
            const char* option;
        } quotas[] = {
            {limits.per_user, count_user.get(), b.created_by, "user", "bookmarks-per-user"},
            {limits.per_session, count_session.get(), b.session, "session",
             "bookmarks-per-session"},
        };
        for (const auto& q : quotas) {
            if (q.limit == 0)
                continue;
            auto n = count(q.stmt, q.key);
            if (!n)
                return std::unexpected(storage_error(n.error()));
            if (static_cast<std::uint64_t>(*n) >= q.limit)
                return std::unexpected(BookmarkError{
                    BookmarkErrorKind::limit,
                    fmt::format("{} \"{}\" has {} bookmarks, the server's limit per {} ({} {})",
                                q.of, q.key, *n, q.of, q.option, q.limit),
                    {}});
        }
        return {};
    }

    // The jobs, on the store thread.

    std::expected<Bookmark, BookmarkError> do_save(Bookmark b) {
        if (auto ok = validate(b); !ok)
            return std::unexpected(BookmarkError{BookmarkErrorKind::invalid, ok.error(), {}});
        check_file();
        if (file_gone)
            return std::unexpected(storage_error(gone_message));
        if (b.created_at_ms == 0)
            b.created_at_ms = now_ms();
        if (auto ok = exec(begin.get(), "cannot begin the transaction"); !ok)
            return std::unexpected(storage_error(ok.error()));
        auto ok = check_quota(b);
        if (ok) {
            if (auto inserted = insert_row(b); !inserted)
                ok = std::unexpected(storage_error(inserted.error()));
        }
        if (ok) {
            if (auto committed = exec(commit.get(), "cannot commit"); !committed)
                ok = std::unexpected(storage_error(committed.error()));
        }
        if (!ok) {
            // A failed COMMIT may leave the transaction open (SQLITE_BUSY), or sqlite may have
            // rolled it back already (SQLITE_FULL, an I/O error).
            if (!sqlite3_get_autocommit(db.get())) {
                if (auto rolled = exec(rollback.get(), "cannot roll back"); !rolled)
                    log_error("{}", rolled.error());
            }
            return std::unexpected(std::move(ok.error()));
        }
        return b;
    }

    std::expected<void, std::string> insert_row(Bookmark& b) {
        sqlite3_stmt* s = insert.get();
        StmtUse use(s);
        for (auto r : {bind_text(s, 1, b.session), bind_text(s, 2, b.dataset),
                       bind_text(s, 3, b.name), bind_text(s, 4, b.scene_json),
                       bind_text(s, 5, b.created_by), bind_int(s, 6, b.created_at_ms)}) {
            if (!r)
                return r;
        }
        if (sqlite3_step(s) != SQLITE_DONE)
            return std::unexpected(fail("cannot insert the bookmark"));
        b.id = sqlite3_last_insert_rowid(db.get());
        return {};
    }

    std::expected<std::vector<Bookmark>, std::string> do_list(const BookmarkQuery& q) {
        check_file();  // reads go on from the file the connection has open
        sqlite3_stmt* s = q.session && q.dataset ? list_both.get()
                          : q.session            ? list_session.get()
                          : q.dataset            ? list_dataset.get()
                                                 : list_all.get();
        StmtUse use(s);
        const auto limit = static_cast<std::int64_t>(
            std::min<std::size_t>(q.limit, std::numeric_limits<std::int64_t>::max()));
        if (auto ok = bind_int(s, 1, limit); !ok)
            return std::unexpected(ok.error());
        if (q.session) {
            if (auto ok = bind_text(s, 2, *q.session); !ok)
                return std::unexpected(ok.error());
        }
        if (q.dataset) {
            if (auto ok = bind_text(s, 3, *q.dataset); !ok)
                return std::unexpected(ok.error());
        }
        std::vector<Bookmark> out;
        int rc = 0;
        while ((rc = sqlite3_step(s)) == SQLITE_ROW)
            out.push_back(read_row(s));
        if (rc != SQLITE_DONE)
            return std::unexpected(fail("cannot list bookmarks"));
        return out;
    }

    std::expected<std::optional<Bookmark>, std::string> do_get(std::int64_t id) {
        check_file();
        sqlite3_stmt* s = select_id.get();
        StmtUse use(s);
        if (auto ok = bind_int(s, 1, id); !ok)
            return std::unexpected(ok.error());
        const int rc = sqlite3_step(s);
        if (rc == SQLITE_DONE)
            return std::optional<Bookmark>();
        if (rc != SQLITE_ROW)
            return std::unexpected(fail(fmt::format("cannot read bookmark {}", id)));
        return std::optional<Bookmark>(read_row(s));
    }

    std::expected<bool, std::string> do_remove(std::int64_t id) {
        check_file();
        if (file_gone)
            return std::unexpected(gone_message);
        sqlite3_stmt* s = delete_id.get();
        StmtUse use(s);
        if (auto ok = bind_int(s, 1, id); !ok)
            return std::unexpected(ok.error());
        if (sqlite3_step(s) != SQLITE_DONE)
            return std::unexpected(fail(fmt::format("cannot remove bookmark {}", id)));
        return sqlite3_changes64(db.get()) > 0;
    }

    std::expected<std::string, std::string> do_integrity_check() {
        sqlite3_stmt* s = integrity.get();
        StmtUse use(s);
        std::string out;
        int rc = 0;
        while ((rc = sqlite3_step(s)) == SQLITE_ROW) {
            if (!out.empty())
                out += '\n';
            out += column_text(s, 0);
        }
        if (rc != SQLITE_DONE)
            return std::unexpected(fail("cannot run the integrity check"));
        return out;
    }

    /// Runs `f`, turning an exception (only std::bad_alloc is expected) into an error.
    template <class F>
    auto guarded(F&& f) -> decltype(f()) {
        using E = typename decltype(f())::error_type;
        try {
            return f();
        } catch (const std::exception& e) {
            return std::unexpected(
                error_from<E>(fmt::format("bookmark store {}: {}", path, e.what())));
        } catch (...) {
            return std::unexpected(
                error_from<E>(fmt::format("bookmark store {}: unknown exception", path)));
        }
    }

    /// Calls a job's callback; one that throws is logged, and the store carries on.
    template <class Done, class R>
    void deliver(std::string_view kind, Done& done, R&& result) {
        if (!done)
            return;
        try {
            done(std::forward<R>(result));
        } catch (const std::exception& e) {
            log_error("bookmark store {}: a {} callback threw: {}", path, kind, e.what());
        } catch (...) {
            log_error("bookmark store {}: a {} callback threw", path, kind);
        }
    }

    /// The worker's last step, after every queued job: a file removed since the last job is
    /// noticed (and its contents rescued) before the connection closes.
    void at_exit() {
        try {
            check_file();
        } catch (...) {
            log_error("bookmark store {}: checking the file at close threw", path);
        }
    }
};

BookmarkStore::BookmarkStore(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {
    Impl* p = impl_.get();
    WorkQueue::Options o;
    o.name = "bookmark store";
    o.drain_on_stop = true;
    o.on_exit = [p] {
        p->at_exit();
        if (p->delete_on_exit)
            delete p;  // and with it the queue, whose state lives until this thread ends
    };
    impl_->queue = std::make_unique<WorkQueue>(std::move(o));
}

BookmarkStore::~BookmarkStore() {
    if (impl_->on_store_thread()) {
        // The last owner let go in a callback on the store's own thread (a connection whose
        // last reference a bookmark reply held): the thread cannot join itself. It runs what is
        // queued, closes the database and frees the store when its last job has run.
        impl_->delete_on_exit = true;
        impl_->queue->stop();
        (void)impl_.release();
        return;
    }
    impl_->queue->stop();
}

std::expected<std::unique_ptr<BookmarkStore>, std::string> BookmarkStore::open(
    const std::string& path, BookmarkLimits limits) {
    if (path.empty())
        return std::unexpected(std::string("bookmark store: no path given"));
    if (!(limits.rate_per_s >= 0) || !(limits.burst >= 0))
        return std::unexpected(
            fmt::format("bookmark store {}: the save rate ({}) and burst ({}) must not be negative",
                        path, limits.rate_per_s, limits.burst));
    try {
        auto impl = std::make_unique<Impl>();
        impl->path = path;
        impl->limits = limits;
        if (path != ":memory:") {
            const std::filesystem::path parent = std::filesystem::path(path).parent_path();
            std::error_code ec;
            if (!parent.empty())
                std::filesystem::create_directories(parent, ec);
            if (ec)
                return std::unexpected(fmt::format("bookmark store {}: cannot create {}: {}", path,
                                                   parent.string(), ec.message()));
        }
        sqlite3* raw = nullptr;
        const int rc = sqlite3_open_v2(
            path.c_str(), &raw, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE | SQLITE_OPEN_NOMUTEX,
            nullptr);
        impl->db.reset(raw);  // closed on every path out, even when the open failed
        if (rc != SQLITE_OK)
            return std::unexpected(
                fmt::format("bookmark store {}: cannot open: {}", path,
                            raw != nullptr ? sqlite3_errmsg(raw) : sqlite3_errstr(rc)));
        if (auto ok = impl->set_up(); !ok)
            return std::unexpected(ok.error());
        if (auto ok = impl->prepare_all(); !ok)
            return std::unexpected(ok.error());
        // Starts the store thread; from here on only that thread uses the connection.
        return std::unique_ptr<BookmarkStore>(new BookmarkStore(std::move(impl)));
    } catch (const std::exception& e) {
        return std::unexpected(fmt::format("bookmark store {}: {}", path, e.what()));
    }
}

const std::string& BookmarkStore::path() const {
    return impl_->path;
}

const BookmarkLimits& BookmarkStore::limits() const {
    return impl_->limits;
}

std::optional<BookmarkError> BookmarkStore::take_rate(const std::string& user) {
    const BookmarkLimits& l = impl_->limits;
    if (l.rate_per_s <= 0)
        return std::nullopt;
    const double burst = std::max(l.burst, 1.0);
    const auto now = TokenBucket::Clock::now();
    std::lock_guard lock(impl_->rate_mutex);
    auto& rates = impl_->rates;
    if (rates.size() >= kMaxRateBuckets && !rates.contains(user)) {
        // A full bucket is the same as none.
        for (auto it = rates.begin(); it != rates.end();)
            it = it->second.available(now) >= burst ? rates.erase(it) : std::next(it);
    }
    auto it = rates.try_emplace(user, l.rate_per_s, burst, now).first;
    if (it->second.try_take(now))
        return std::nullopt;
    const auto wait = std::chrono::ceil<std::chrono::milliseconds>(it->second.time_until(now));
    return BookmarkError{
        BookmarkErrorKind::rate,
        fmt::format("user \"{}\" saves bookmarks faster than the server's limit of {:g} a "
                    "second, {:g} at once (bookmark-rate {:g}, bookmark-burst {:g}); the next save "
                    "is allowed in {:.1f} s",
                    user, l.rate_per_s, burst, l.rate_per_s, burst, wait.count() / 1000.0),
        wait};
}

std::size_t BookmarkStore::queued() const {
    return impl_->queue->queued();
}

void BookmarkStore::post(std::function<void()> job) {
    // Refused only once the store is being destroyed (a callback that asks again while the
    // queue drains): that request is not answered.
    if (!impl_->queue->post(std::move(job)))
        log_warn("bookmark store {}: a request after the store closed was dropped", impl_->path);
}

void BookmarkStore::save(Bookmark b, SaveDone done) {
    Impl* p = impl_.get();
    if (auto refused = take_rate(b.created_by)) {
        // Answered on the store thread like any other result, in queue order; nothing is
        // written.
        post([p, e = std::move(*refused), done = std::move(done)]() mutable {
            p->deliver("save", done, std::expected<Bookmark, BookmarkError>(std::unexpected(e)));
        });
        return;
    }
    post([p, b = std::move(b), done = std::move(done)]() mutable {
        p->deliver("save", done, p->guarded([&] { return p->do_save(std::move(b)); }));
    });
}

void BookmarkStore::list(BookmarkQuery q, ListDone done) {
    Impl* p = impl_.get();
    post([p, q = std::move(q), done = std::move(done)]() mutable {
        p->deliver("list", done, p->guarded([&] { return p->do_list(q); }));
    });
}

void BookmarkStore::get(std::int64_t id, GetDone done) {
    Impl* p = impl_.get();
    post([p, id, done = std::move(done)]() mutable {
        p->deliver("get", done, p->guarded([&] { return p->do_get(id); }));
    });
}

void BookmarkStore::remove(std::int64_t id, RemoveDone done) {
    Impl* p = impl_.get();
    post([p, id, done = std::move(done)]() mutable {
        p->deliver("remove", done, p->guarded([&] { return p->do_remove(id); }));
    });
}

template <class R>
R BookmarkStore::run_sync(std::function<R()> work) {
    if (impl_->on_store_thread())
        return work();  // from a callback: waiting for the queue would never end
    std::promise<R> result;
    std::future<R> ready = result.get_future();
    post([&] { result.set_value(work()); });
    return ready.get();
}

std::expected<Bookmark, BookmarkError> BookmarkStore::save_sync(Bookmark b) {
    Impl* p = impl_.get();
    if (auto refused = take_rate(b.created_by))
        return std::unexpected(std::move(*refused));
    return run_sync<std::expected<Bookmark, BookmarkError>>(
        [p, &b] { return p->guarded([&] { return p->do_save(std::move(b)); }); });
}

std::expected<std::vector<Bookmark>, std::string> BookmarkStore::list_sync(BookmarkQuery q) {
    Impl* p = impl_.get();
    return run_sync<std::expected<std::vector<Bookmark>, std::string>>(
        [p, &q] { return p->guarded([&] { return p->do_list(q); }); });
}

std::expected<std::optional<Bookmark>, std::string> BookmarkStore::get_sync(std::int64_t id) {
    Impl* p = impl_.get();
    return run_sync<std::expected<std::optional<Bookmark>, std::string>>(
        [p, id] { return p->guarded([&] { return p->do_get(id); }); });
}

std::expected<bool, std::string> BookmarkStore::remove_sync(std::int64_t id) {
    Impl* p = impl_.get();
    return run_sync<std::expected<bool, std::string>>(
        [p, id] { return p->guarded([&] { return p->do_remove(id); }); });
}

std::expected<std::string, std::string> BookmarkStore::integrity_check_sync() {
    Impl* p = impl_.get();
    return run_sync<std::expected<std::string, std::string>>(
        [p] { return p->guarded([&] { return p->do_integrity_check(); }); });
}

}  // namespace tc
