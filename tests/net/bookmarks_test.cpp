#include "net/bookmarks.hpp"

#include <fcntl.h>
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <poll.h>
#include <signal.h>
#include <sqlite3.h>
#include <sys/ioctl.h>
#include <sys/mount.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>

#include <linux/fs.h>  // after sys/mount.h, whose MS_ flags it would otherwise redefine

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <climits>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <future>
#include <iostream>
#include <iterator>
#include <latch>
#include <memory>
#include <mutex>
#include <optional>
#include <ostream>
#include <set>
#include <stdexcept>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "core/log.hpp"

namespace tc {

// For gtest messages (found by argument-dependent lookup, so not in the unnamed namespace).
void PrintTo(const Bookmark& b, std::ostream* os) {
    *os << "Bookmark{id=" << b.id << " session=" << b.session << " dataset=" << b.dataset
        << " name=" << b.name << " scene=" << b.scene_json.size() << " bytes"
        << " created_by=" << b.created_by << " created_at_ms=" << b.created_at_ms << "}";
}

std::ostream& operator<<(std::ostream& os, const BookmarkError& e) {
    static constexpr const char* kKinds[] = {"invalid", "limit", "rate", "storage"};
    return os << kKinds[static_cast<int>(e.kind)] << ": " << e.message;
}

namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;

/// A fresh directory under the system's temporary one, removed with everything in it.
class TempDir {
  public:
    TempDir() {
        std::string tmpl = (fs::temp_directory_path() / "tc-bookmarks-XXXXXX").string();
        if (mkdtemp(tmpl.data()) == nullptr)
            throw std::runtime_error("mkdtemp failed");
        path_ = tmpl;
    }
    ~TempDir() {
        std::error_code ec;
        fs::remove_all(path_, ec);
    }
    TempDir(const TempDir&) = delete;
    TempDir& operator=(const TempDir&) = delete;
    const fs::path& path() const { return path_; }
    std::string file(const std::string& name) const { return (path_ / name).string(); }

  private:
    fs::path path_;
};

/// A plain sqlite connection, for setting up and inspecting files behind the store's back.
class RawDb {
  public:
    explicit RawDb(const std::string& path) {
        if (sqlite3_open_v2(path.c_str(), &db_, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE,
                            nullptr) != SQLITE_OK)
            ADD_FAILURE() << "cannot open " << path << ": " << sqlite3_errmsg(db_);
    }
    ~RawDb() { sqlite3_close(db_); }
    RawDb(const RawDb&) = delete;
    RawDb& operator=(const RawDb&) = delete;

    void exec(const char* sql) {
        char* err = nullptr;
        if (sqlite3_exec(db_, sql, nullptr, nullptr, &err) != SQLITE_OK)
            ADD_FAILURE() << sql << ": " << (err ? err : "?");
        sqlite3_free(err);
    }
    /// Column `col` of every row, joined by newlines.
    std::string text(const char* sql, int col = 0) {
        sqlite3_stmt* s = nullptr;
        if (sqlite3_prepare_v2(db_, sql, -1, &s, nullptr) != SQLITE_OK) {
            ADD_FAILURE() << sql << ": " << sqlite3_errmsg(db_);
            return {};
        }
        std::string out;
        int rc = 0;
        while ((rc = sqlite3_step(s)) == SQLITE_ROW) {
            if (!out.empty())
                out += '\n';
            const unsigned char* t = sqlite3_column_text(s, col);
            out += t ? reinterpret_cast<const char*>(t) : "";
        }
        if (rc != SQLITE_DONE)
            ADD_FAILURE() << sql << ": " << sqlite3_errmsg(db_);
        sqlite3_finalize(s);
        return out;
    }

  private:
    sqlite3* db_ = nullptr;
};

std::unique_ptr<BookmarkStore> open_or_fail(const std::string& path) {
    auto s = BookmarkStore::open(path);
    EXPECT_TRUE(s.has_value()) << (s ? "" : s.error());
    return s ? std::move(*s) : nullptr;
}

Bookmark make(std::string session, std::string dataset, std::string name,
              std::int64_t created_at_ms = 0) {
    Bookmark b;
    b.session = std::move(session);
    b.dataset = std::move(dataset);
    b.name = std::move(name);
    b.scene_json = R"({"version":1,"camera":{"yaw":30}})";
    b.created_by = "dr-lee";
    b.created_at_ms = created_at_ms;
    return b;
}

std::vector<std::string> names(const std::vector<Bookmark>& bs) {
    std::vector<std::string> out;
    for (const auto& b : bs)
        out.push_back(b.name);
    return out;
}

/// get_sync, failing the test on an error (and then giving nullopt).
std::optional<Bookmark> found(BookmarkStore& store, std::int64_t id) {
    auto r = store.get_sync(id);
    EXPECT_TRUE(r) << (r ? "" : r.error());
    return r ? *r : std::nullopt;
}

std::int64_t now_ms() {
    return std::chrono::duration_cast<std::chrono::milliseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
}

TEST(BookmarkStore, OpensInMemory) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    EXPECT_EQ(store->path(), ":memory:");
    EXPECT_EQ(store->queued(), 0u);
    auto all = store->list_sync({});
    ASSERT_TRUE(all) << all.error();
    EXPECT_TRUE(all->empty());
    EXPECT_EQ(store->integrity_check_sync(), "ok");
}

TEST(BookmarkStore, RefusesEmptyPathAndUncreatableDirectory) {
    EXPECT_FALSE(BookmarkStore::open(""));
    TempDir dir;
    { std::ofstream(dir.file("plain")) << "x"; }
    const std::string path = dir.file("plain/sub/bookmarks.db");
    auto s = BookmarkStore::open(path);
    ASSERT_FALSE(s);
    EXPECT_NE(s.error().find(path), std::string::npos) << s.error();
}

TEST(BookmarkStore, RoundTripOfEveryField) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    Bookmark b;
    b.session = "review-7f3a";
    b.dataset = "colin27-dti";
    b.name = "Corpus callosum, sagittal \xE2\x80\x94 \"genu\"";  // UTF-8 and quotes
    b.scene_json = R"({"camera":{"yaw":12.5,"pitch":-3},"lens":{"on":true},"note":"a'b\"c"})";
    b.created_by = "dr. O'Neil";
    b.created_at_ms = 1'765'000'000'123;
    auto saved = store->save_sync(b);
    ASSERT_TRUE(saved) << saved.error();
    EXPECT_GT(saved->id, 0);
    Bookmark want = b;
    want.id = saved->id;
    EXPECT_EQ(*saved, want);
    auto got = store->get_sync(saved->id);
    ASSERT_TRUE(got) << got.error();
    ASSERT_TRUE(got->has_value());
    EXPECT_EQ(**got, want);

    // created_at_ms 0: the store sets it to now.
    const std::int64_t before = now_ms();
    auto stamped = store->save_sync(make("s", "d", "stamped"));
    const std::int64_t after = now_ms();
    ASSERT_TRUE(stamped) << stamped.error();
    EXPECT_GE(stamped->created_at_ms, before);
    EXPECT_LE(stamped->created_at_ms, after);
    EXPECT_EQ(found(*store, stamped->id), std::optional<Bookmark>(*stamped));

    // The largest allowed scene and name survive byte for byte.
    Bookmark big = make("s", "d", std::string(kBookmarkNameMaxBytes, 'n'));
    big.scene_json.assign(kBookmarkSceneMaxBytes, ' ');
    for (std::size_t i = 0; i < big.scene_json.size(); i += 7)
        big.scene_json[i] = static_cast<char>('a' + i % 26);
    auto saved_big = store->save_sync(big);
    ASSERT_TRUE(saved_big) << saved_big.error();
    auto got_big = store->get_sync(saved_big->id);
    ASSERT_TRUE(got_big && got_big->has_value());
    EXPECT_EQ((*got_big)->scene_json, big.scene_json);
    EXPECT_EQ((*got_big)->name, big.name);
}

TEST(BookmarkStore, GetAndRemoveOfMissingIds) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    EXPECT_EQ(found(*store, 1), std::nullopt);
    EXPECT_EQ(found(*store, -5), std::nullopt);
    auto b = store->save_sync(make("s", "d", "one"));
    ASSERT_TRUE(b);
    EXPECT_EQ(store->remove_sync(b->id), true);
    EXPECT_EQ(store->remove_sync(b->id), false);
    EXPECT_EQ(found(*store, b->id), std::nullopt);
}

TEST(BookmarkStore, AsyncFormsRunCallbacksOnTheStoreThread) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    const auto caller = std::this_thread::get_id();

    std::promise<std::pair<std::expected<Bookmark, BookmarkError>, std::thread::id>> saved;
    store->save(make("s", "d", "async"), [&](std::expected<Bookmark, BookmarkError> r) {
        saved.set_value({std::move(r), std::this_thread::get_id()});
    });
    auto [b, save_thread] = saved.get_future().get();
    ASSERT_TRUE(b) << b.error();
    EXPECT_NE(save_thread, caller);

    std::promise<std::expected<std::vector<Bookmark>, std::string>> listed;
    store->list({.session = "s"}, [&](auto r) { listed.set_value(std::move(r)); });
    auto l = listed.get_future().get();
    ASSERT_TRUE(l);
    EXPECT_EQ(*l, std::vector<Bookmark>{*b});

    std::promise<std::expected<std::optional<Bookmark>, std::string>> got;
    store->get(b->id, [&](auto r) { got.set_value(std::move(r)); });
    auto g = got.get_future().get();
    ASSERT_TRUE(g) << g.error();
    EXPECT_EQ(*g, std::optional<Bookmark>(*b));

    std::promise<std::expected<bool, std::string>> removed;
    store->remove(b->id, [&](auto r) { removed.set_value(std::move(r)); });
    EXPECT_EQ(removed.get_future().get(), true);

    // An empty callback is allowed.
    store->save(make("s", "d", "fire and forget"), nullptr);
    auto after = store->list_sync({});
    ASSERT_TRUE(after);
    EXPECT_EQ(names(*after), std::vector<std::string>{"fire and forget"});
}

TEST(BookmarkStore, ListNewestFirstWithFiltersAndLimit) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    // Saved out of time order; "t5a" and "t5b" share a time (the later id counts as newer).
    const struct {
        const char* session;
        const char* dataset;
        const char* name;
        std::int64_t t;
    } rows[] = {
        {"s1", "d1", "t3", 3000}, {"s2", "d1", "t1", 1000}, {"s1", "d2", "t5a", 5000},
        {"s2", "d2", "t4", 4000}, {"s1", "d1", "t2", 2000}, {"s1", "d2", "t5b", 5000},
        {"s2", "d1", "t6", 6000},
    };
    for (const auto& r : rows)
        ASSERT_TRUE(store->save_sync(make(r.session, r.dataset, r.name, r.t)));

    using V = std::vector<std::string>;
    auto list = [&](BookmarkQuery q) {
        auto r = store->list_sync(std::move(q));
        EXPECT_TRUE(r) << (r ? "" : r.error());
        return r ? names(*r) : V{};
    };
    EXPECT_EQ(list({}), (V{"t6", "t5b", "t5a", "t4", "t3", "t2", "t1"}));
    EXPECT_EQ(list({.session = "s1"}), (V{"t5b", "t5a", "t3", "t2"}));
    EXPECT_EQ(list({.dataset = "d1"}), (V{"t6", "t3", "t2", "t1"}));
    EXPECT_EQ(list({.session = "s1", .dataset = "d2"}), (V{"t5b", "t5a"}));
    EXPECT_EQ(list({.session = "s2", .dataset = "d2"}), (V{"t4"}));
    EXPECT_EQ(list({.session = "nope"}), V{});
    EXPECT_EQ(list({.session = "s1", .dataset = "nope"}), V{});
    EXPECT_EQ(list({.limit = 3}), (V{"t6", "t5b", "t5a"}));
    EXPECT_EQ(list({.session = "s1", .limit = 2}), (V{"t5b", "t5a"}));
    EXPECT_EQ(list({.dataset = "d1", .limit = 1}), (V{"t6"}));
    EXPECT_EQ(list({.limit = 0}), V{});
    EXPECT_EQ(list({.limit = static_cast<std::size_t>(-1)}).size(), 7u);
    // A filter value is a parameter, not SQL.
    EXPECT_EQ(list({.session = "s1' OR '1'='1"}), V{});
}

TEST(BookmarkStore, IdsIncreaseAndAreNotReused) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    std::int64_t last = 0;
    for (int i = 0; i < 5; ++i) {
        auto b = store->save_sync(make("s", "d", fmt::format("b{}", i)));
        ASSERT_TRUE(b) << b.error();
        EXPECT_GT(b->id, last);
        last = b->id;
    }
    ASSERT_EQ(store->remove_sync(last), true);  // the newest
    auto b = store->save_sync(make("s", "d", "after remove"));
    ASSERT_TRUE(b);
    EXPECT_GT(b->id, last);
}

TEST(BookmarkStore, PersistsAcrossCloseAndReopen) {
    TempDir dir;
    const std::string path = dir.file("nested/dirs/bookmarks.db");  // parents are created
    std::vector<Bookmark> kept;
    std::int64_t removed = 0;
    {
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        EXPECT_EQ(store->path(), path);
        for (int i = 0; i < 3; ++i) {
            auto b = store->save_sync(make("s", "d", fmt::format("b{}", i), 1000 + i));
            ASSERT_TRUE(b);
            kept.push_back(*b);
        }
        removed = kept[1].id;
        ASSERT_EQ(store->remove_sync(removed), true);
        kept.erase(kept.begin() + 1);
    }
    {
        RawDb raw(path);
        EXPECT_EQ(raw.text("PRAGMA journal_mode"), "wal");
        EXPECT_EQ(raw.text("PRAGMA user_version"), "2");
        EXPECT_EQ(raw.text("PRAGMA application_id"), "1413694029");
    }
    auto store = open_or_fail(path);
    ASSERT_TRUE(store);
    auto all = store->list_sync({});
    ASSERT_TRUE(all);
    std::reverse(kept.begin(), kept.end());  // newest first
    EXPECT_EQ(*all, kept);
    EXPECT_EQ(found(*store, removed), std::nullopt);
    auto next = store->save_sync(make("s", "d", "after reopen"));
    ASSERT_TRUE(next);
    EXPECT_GT(next->id, kept.front().id);
}

TEST(BookmarkStore, DestructorRunsQueuedJobs) {
    TempDir dir;
    const std::string path = dir.file("b.db");
    std::atomic<int> done{0};
    std::atomic<int> failed{0};
    {
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        for (int i = 0; i < 40; ++i) {
            store->save(make("s", "d", fmt::format("q{}", i)), [&](auto r) {
                ++done;
                if (!r)
                    ++failed;
            });
        }
    }  // destroyed at once, with most of them queued
    EXPECT_EQ(done.load(), 40);
    EXPECT_EQ(failed.load(), 0);
    auto store = open_or_fail(path);
    ASSERT_TRUE(store);
    auto all = store->list_sync({.limit = 1000});
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), 40u);
}

TEST(BookmarkStore, QueuedCountsJobsNotYetRun) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    std::latch started(1);
    std::latch release(1);
    store->get(1, [&](auto) {
        started.count_down();
        release.wait();  // holds the store thread
    });
    started.wait();
    EXPECT_EQ(store->queued(), 0u);
    for (int i = 0; i < 3; ++i)
        store->save(make("s", "d", "x"), nullptr);
    EXPECT_EQ(store->queued(), 3u);
    release.count_down();
    auto all = store->list_sync({});  // after the three saves
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), 3u);
    EXPECT_EQ(store->queued(), 0u);
}

TEST(BookmarkStore, RefusesAFileThatIsNotADatabase) {
    TempDir dir;
    const std::string path = dir.file("notes.txt");
    const std::string content(4096, 'z');
    { std::ofstream(path) << content; }
    auto s = BookmarkStore::open(path);
    ASSERT_FALSE(s);
    EXPECT_NE(s.error().find(path), std::string::npos) << s.error();
    EXPECT_NE(s.error().find("not a tensorcast bookmark database"), std::string::npos) << s.error();
    std::ifstream in(path);
    const std::string after((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    EXPECT_EQ(after, content);  // untouched
}

TEST(BookmarkStore, RefusesAnotherApplicationsDatabase) {
    TempDir dir;
    const std::string tables = dir.file("other.db");
    const std::string app_id = dir.file("other-app.db");
    {
        RawDb raw(tables);
        raw.exec("CREATE TABLE notes (id INTEGER PRIMARY KEY, body TEXT)");
        raw.exec("INSERT INTO notes (body) VALUES ('hello')");
        RawDb raw2(app_id);
        raw2.exec("PRAGMA application_id = 42");
        raw2.exec("PRAGMA user_version = 1");
    }
    for (const std::string& path : {tables, app_id}) {
        SCOPED_TRACE(path);
        auto s = BookmarkStore::open(path);
        ASSERT_FALSE(s);
        EXPECT_NE(s.error().find(path), std::string::npos) << s.error();
        EXPECT_NE(s.error().find("not a tensorcast bookmark database"), std::string::npos)
            << s.error();
    }
    // Nothing was changed: no WAL switch, no tables added.
    RawDb raw(tables);
    EXPECT_EQ(raw.text("PRAGMA journal_mode"), "delete");
    EXPECT_EQ(raw.text("SELECT name FROM sqlite_schema ORDER BY name"), "notes");
    EXPECT_EQ(raw.text("SELECT body FROM notes"), "hello");
}

TEST(BookmarkStore, RefusesANewerSchema) {
    TempDir dir;
    const std::string path = dir.file("b.db");
    {
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        ASSERT_TRUE(store->save_sync(make("s", "d", "kept")));
    }
    {
        RawDb raw(path);
        raw.exec("PRAGMA user_version = 99");
    }
    auto s = BookmarkStore::open(path);
    ASSERT_FALSE(s);
    EXPECT_NE(s.error().find(path), std::string::npos) << s.error();
    EXPECT_NE(s.error().find("newer"), std::string::npos) << s.error();
    EXPECT_NE(s.error().find("99"), std::string::npos) << s.error();
}

TEST(BookmarkStore, ValidatesSaves) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    auto refused = [&](Bookmark b, const std::string& word) {
        auto r = store->save_sync(std::move(b));
        ASSERT_FALSE(r) << "saved " << r->name;
        EXPECT_EQ(r.error().kind, BookmarkErrorKind::invalid) << r.error();
        EXPECT_NE(r.error().message.find(word), std::string::npos) << r.error();
    };
    refused(make("s", "d", ""), "name");
    refused(make("s", "d", std::string(kBookmarkNameMaxBytes + 1, 'n')), "name");
    Bookmark big = make("s", "d", "big");
    big.scene_json.assign(kBookmarkSceneMaxBytes + 1, ' ');
    refused(big, "scene");
    refused(make("", "d", "n"), "session");
    refused(make("s", "", "n"), "dataset");
    auto all = store->list_sync({});
    ASSERT_TRUE(all);
    EXPECT_TRUE(all->empty());
    // The limits themselves are allowed (see RoundTripOfEveryField for the largest).
    EXPECT_TRUE(store->save_sync(make("s", "d", "n")));
}

TEST(BookmarkStore, ThrowingCallbackDoesNotStopTheStore) {
    std::mutex log_mutex;
    std::vector<std::string> lines;
    set_log_sink([&](std::string_view line) {
        std::lock_guard lock(log_mutex);
        lines.emplace_back(line);
    });
    {
        auto store = open_or_fail(":memory:");
        ASSERT_TRUE(store);
        store->save(make("s", "d", "a"), [](auto) { throw std::runtime_error("boom"); });
        store->get(1, [](auto) { throw 42; });
        auto b = store->save_sync(make("s", "d", "b"));
        ASSERT_TRUE(b) << b.error();
        auto all = store->list_sync({});
        ASSERT_TRUE(all);
        EXPECT_EQ(names(*all), (std::vector<std::string>{"b", "a"}));
    }
    set_log_sink({});
    std::lock_guard lock(log_mutex);
    int threw = 0;
    for (const auto& l : lines)
        threw += l.find("callback threw") != std::string::npos;
    EXPECT_EQ(threw, 2);
    EXPECT_TRUE(std::any_of(lines.begin(), lines.end(), [](const std::string& l) {
        return l.find("boom") != std::string::npos;
    }));
}

TEST(BookmarkStore, SyncCallFromACallbackRunsInline) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    std::promise<std::expected<std::optional<Bookmark>, std::string>> got;
    store->save(make("s", "d", "inline"), [&](std::expected<Bookmark, BookmarkError> r) {
        got.set_value(store->get_sync(r ? r->id : -1));  // would deadlock if it queued
    });
    auto g = got.get_future().get();
    ASSERT_TRUE(g && g->has_value());
    EXPECT_EQ((*g)->name, "inline");
}

TEST(BookmarkStore, TheLastOwnerMayLetGoInOneOfItsCallbacks) {
    // A connection holds the store (through its server config) and a bookmark reply holds the
    // connection: when that reply is the last owner, the store is destroyed on its own thread,
    // which cannot join itself (std::thread::join threw EDEADLK: "Resource deadlock avoided",
    // and the process terminated). The jobs queued after it still run; then the store is freed.
    TempDir dir;
    const std::string path = dir.file("b.db");
    std::shared_ptr<BookmarkStore> store = open_or_fail(path);
    ASSERT_TRUE(store);
    std::promise<void> main_let_go, released, later;
    auto last_owner = store;
    store->save(make("s", "d", "first"),
                [owner = std::move(last_owner), go = main_let_go.get_future().share(),
                 &released](auto r) mutable {
                    EXPECT_TRUE(r);
                    go.wait();
                    owner.reset();  // the last reference, on the store's thread
                    released.set_value();
                });
    store->save(make("s", "d", "second"), [&later](auto r) {
        EXPECT_TRUE(r) << "queued before the store was released, it still runs";
        later.set_value();
    });
    store.reset();  // the callback's copy is the last owner now
    main_let_go.set_value();
    EXPECT_EQ(released.get_future().wait_for(10s), std::future_status::ready);
    EXPECT_EQ(later.get_future().wait_for(10s), std::future_status::ready);
    // Both saves are in the database.
    auto reopened = open_or_fail(path);
    ASSERT_TRUE(reopened);
    auto all = reopened->list_sync({.limit = 10});
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), 2u);
}

TEST(BookmarkStore, ConcurrentSavesGetDistinctIdsAndAllArePresent) {
    TempDir dir;
    auto store = open_or_fail(dir.file("b.db"));
    ASSERT_TRUE(store);
    constexpr int kThreads = 4;
    constexpr int kEach = 40;
    std::mutex m;
    std::vector<Bookmark> saved;
    std::vector<std::string> errors;
    std::vector<std::thread> threads;
    for (int t = 0; t < kThreads; ++t) {
        threads.emplace_back([&, t] {
            for (int i = 0; i < kEach; ++i) {
                Bookmark b = make(fmt::format("s{}", t), "d", fmt::format("t{}-{}", t, i));
                // Half synchronous, half through the callback.
                if (i % 2 == 0) {
                    auto r = store->save_sync(std::move(b));
                    std::lock_guard lock(m);
                    if (r)
                        saved.push_back(*r);
                    else
                        errors.push_back(r.error().message);
                } else {
                    store->save(std::move(b), [&](std::expected<Bookmark, BookmarkError> r) {
                        std::lock_guard lock(m);
                        if (r)
                            saved.push_back(*r);
                        else
                            errors.push_back(r.error().message);
                    });
                }
            }
        });
    }
    for (auto& t : threads)
        t.join();
    auto all = store->list_sync({.limit = 10'000});  // runs after every queued save
    ASSERT_TRUE(all) << all.error();
    std::lock_guard lock(m);
    EXPECT_TRUE(errors.empty()) << errors.front();
    ASSERT_EQ(saved.size(), std::size_t{kThreads * kEach});
    std::set<std::int64_t> ids;
    for (const auto& b : saved)
        ids.insert(b.id);
    EXPECT_EQ(ids.size(), saved.size());
    ASSERT_EQ(all->size(), saved.size());
    for (const auto& b : saved) {
        auto it =
            std::find_if(all->begin(), all->end(), [&](const Bookmark& x) { return x.id == b.id; });
        ASSERT_NE(it, all->end()) << b.id;
        EXPECT_EQ(*it, b);
    }
    for (int t = 0; t < kThreads; ++t) {
        auto mine = store->list_sync({.session = fmt::format("s{}", t)});
        ASSERT_TRUE(mine);
        EXPECT_EQ(mine->size(), std::size_t{kEach});
    }
}

// ---------------------------------------------------------------------------------------------
// Quotas and the save rate (BookmarkLimits).

/// save_sync, failing the test on an error.
Bookmark saved_or_fail(BookmarkStore& store, Bookmark b) {
    auto r = store.save_sync(std::move(b));
    EXPECT_TRUE(r) << r.error();
    return r ? *r : Bookmark{};
}

Bookmark by(Bookmark b, std::string user) {
    b.created_by = std::move(user);
    return b;
}

TEST(BookmarkStore, LimitsAreNoneByDefaultAndTheServersAreDocumented) {
    auto store = open_or_fail(":memory:");
    ASSERT_TRUE(store);
    EXPECT_EQ(store->limits().per_user, 0u);
    EXPECT_EQ(store->limits().per_session, 0u);
    EXPECT_EQ(store->limits().rate_per_s, 0.0);
    EXPECT_EQ(store->limits().max_db_bytes, 0u);
    // docs/server.md and PROTOCOL.md give these (tensorcast-server serve's defaults).
    const BookmarkLimits d = BookmarkLimits::server_defaults();
    EXPECT_EQ(d.per_user, 1000u);
    EXPECT_EQ(d.per_session, 500u);
    EXPECT_EQ(d.rate_per_s, 1.0);
    EXPECT_EQ(d.burst, 10.0);
    EXPECT_EQ(d.max_db_bytes, 0u);
    BookmarkLimits bad;
    bad.rate_per_s = -1;
    auto refused = BookmarkStore::open(":memory:", bad);
    ASSERT_FALSE(refused);
    EXPECT_NE(refused.error().find("rate"), std::string::npos) << refused.error();
}

TEST(BookmarkStore, PerUserQuotaIsCountedFromTheDatabaseAcrossRestarts) {
    TempDir dir;
    const std::string path = dir.file("b.db");
    BookmarkLimits limits;
    limits.per_user = 3;
    std::int64_t first = 0;
    {
        auto s = BookmarkStore::open(path, limits);
        ASSERT_TRUE(s) << s.error();
        auto& store = *s;
        // Over two sessions: the quota is per user, whatever the session.
        for (const char* session : {"s1", "s1", "s2"}) {
            auto b = store->save_sync(make(session, "d", "lee"));
            ASSERT_TRUE(b) << b.error();
            if (first == 0)
                first = b->id;
        }
        auto r = store->save_sync(make("s3", "d", "one too many"));
        ASSERT_FALSE(r);
        EXPECT_EQ(r.error().kind, BookmarkErrorKind::limit) << r.error();
        for (const char* word :
             {"\"dr-lee\"", "has 3 bookmarks", "per user", "bookmarks-per-user 3"})
            EXPECT_NE(r.error().message.find(word), std::string::npos) << word << ": " << r.error();
        // Another user is not affected.
        auto park = store->save_sync(by(make("s3", "d", "park"), "dr-park"));
        EXPECT_TRUE(park) << park.error();
        // The async form answers the same, through its callback.
        std::promise<std::expected<Bookmark, BookmarkError>> got;
        store->save(make("s3", "d", "async"), [&](auto res) { got.set_value(std::move(res)); });
        auto a = got.get_future().get();
        ASSERT_FALSE(a);
        EXPECT_EQ(a.error().kind, BookmarkErrorKind::limit);
    }
    {
        RawDb raw(path);
        EXPECT_EQ(raw.text("SELECT count(*) FROM bookmarks WHERE created_by = 'dr-lee'"), "3");
    }
    // After a restart the count comes from the database.
    auto s = BookmarkStore::open(path, limits);
    ASSERT_TRUE(s) << s.error();
    auto& store = *s;
    auto again = store->save_sync(make("s9", "d", "after restart"));
    ASSERT_FALSE(again);
    EXPECT_EQ(again.error().kind, BookmarkErrorKind::limit) << again.error();
    // Removing one makes room for one.
    ASSERT_EQ(store->remove_sync(first), true);
    EXPECT_TRUE(store->save_sync(make("s9", "d", "room again")));
    auto full = store->save_sync(make("s9", "d", "full again"));
    ASSERT_FALSE(full);
    EXPECT_EQ(full.error().kind, BookmarkErrorKind::limit);
}

TEST(BookmarkStore, PerSessionQuotaCountsEveryUser) {
    BookmarkLimits limits;
    limits.per_session = 2;
    auto s = BookmarkStore::open(":memory:", limits);
    ASSERT_TRUE(s) << s.error();
    auto& store = *s;
    ASSERT_TRUE(store->save_sync(make("s1", "d", "a")));
    ASSERT_TRUE(store->save_sync(by(make("s1", "d", "b"), "dr-park")));
    auto r = store->save_sync(by(make("s1", "d", "c"), "dr-kim"));
    ASSERT_FALSE(r);
    EXPECT_EQ(r.error().kind, BookmarkErrorKind::limit);
    for (const char* word : {"session \"s1\"", "has 2 bookmarks", "bookmarks-per-session 2"})
        EXPECT_NE(r.error().message.find(word), std::string::npos) << word << ": " << r.error();
    EXPECT_TRUE(store->save_sync(by(make("s2", "d", "c"), "dr-kim")));  // another session
    auto all = store->list_sync({});
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), 3u);  // the refused one left nothing
}

TEST(BookmarkStore, SaveRateIsPerUserAndRefusesBeforeAnythingIsWritten) {
    BookmarkLimits limits;
    limits.rate_per_s = 1;
    limits.burst = 3;
    auto s = BookmarkStore::open(":memory:", limits);
    ASSERT_TRUE(s) << s.error();
    auto& store = *s;
    for (int i = 0; i < 3; ++i)
        ASSERT_TRUE(store->save_sync(make("s", "d", fmt::format("burst {}", i))));
    auto r = store->save_sync(make("s", "d", "too fast"));
    ASSERT_FALSE(r);
    EXPECT_EQ(r.error().kind, BookmarkErrorKind::rate) << r.error();
    for (const char* word : {"\"dr-lee\"", "bookmark-rate 1", "bookmark-burst 3", "allowed in"})
        EXPECT_NE(r.error().message.find(word), std::string::npos) << word << ": " << r.error();
    EXPECT_GT(r.error().retry_after.count(), 0);
    EXPECT_LE(r.error().retry_after.count(), 1000);
    // The async form: refused through the callback, on the store thread.
    std::promise<std::pair<std::expected<Bookmark, BookmarkError>, std::thread::id>> got;
    store->save(make("s", "d", "async too fast"), [&](auto res) {
        got.set_value({std::move(res), std::this_thread::get_id()});
    });
    auto [a, thread] = got.get_future().get();
    ASSERT_FALSE(a);
    EXPECT_EQ(a.error().kind, BookmarkErrorKind::rate);
    EXPECT_NE(thread, std::this_thread::get_id());
    // Per user: another has its own burst.
    for (int i = 0; i < 3; ++i)
        EXPECT_TRUE(store->save_sync(by(make("s", "d", fmt::format("park {}", i)), "dr-park")));
    auto all = store->list_sync({});
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), 6u);
    // Once the rate has refilled one, the next is allowed.
    std::this_thread::sleep_for(r.error().retry_after + 50ms);
    EXPECT_TRUE(store->save_sync(make("s", "d", "later")));
}

TEST(BookmarkStore, MigratesAVersion1DatabaseAndCountsThroughIndexes) {
    TempDir dir;
    const std::string path = dir.file("v1.db");
    {
        RawDb raw(path);
        raw.exec("PRAGMA journal_mode = WAL");
        raw.exec(
            "PRAGMA application_id = 1413694029;"
            "CREATE TABLE bookmarks (id INTEGER PRIMARY KEY AUTOINCREMENT, session TEXT NOT NULL,"
            " dataset TEXT NOT NULL, name TEXT NOT NULL, scene_json TEXT NOT NULL,"
            " created_by TEXT NOT NULL, created_at_ms INTEGER NOT NULL);"
            "CREATE INDEX bookmarks_by_time ON bookmarks (created_at_ms);"
            "CREATE INDEX bookmarks_by_session ON bookmarks (session, created_at_ms);"
            "CREATE INDEX bookmarks_by_dataset ON bookmarks (dataset, created_at_ms);"
            "PRAGMA user_version = 1;"
            "INSERT INTO bookmarks (session, dataset, name, scene_json, created_by, created_at_ms)"
            " VALUES ('s', 'd', 'old', '{}', 'dr-lee', 5);");
    }
    BookmarkLimits limits;
    limits.per_user = 2;
    {
        auto s = BookmarkStore::open(path, limits);
        ASSERT_TRUE(s) << s.error();
        EXPECT_TRUE((*s)->save_sync(make("s", "d", "new")));
        auto r = (*s)->save_sync(make("s", "d", "third"));  // the old one counts
        ASSERT_FALSE(r);
        EXPECT_EQ(r.error().kind, BookmarkErrorKind::limit);
    }
    RawDb raw(path);
    EXPECT_EQ(raw.text("PRAGMA user_version"), "2");
    EXPECT_EQ(raw.text("SELECT name FROM bookmarks ORDER BY id"), "old\nnew");
    // Both counts read an index only, however many bookmarks there are.
    EXPECT_NE(
        raw.text("EXPLAIN QUERY PLAN SELECT count(*) FROM bookmarks WHERE created_by = 'x'", 3)
            .find("COVERING INDEX bookmarks_by_creator"),
        std::string::npos);
    EXPECT_NE(raw.text("EXPLAIN QUERY PLAN SELECT count(*) FROM bookmarks WHERE session = 'x'", 3)
                  .find("COVERING INDEX bookmarks_by_session"),
              std::string::npos);
}

// ---------------------------------------------------------------------------------------------
// Faults of the database: a full file system, a file removed, replaced or made unwritable while
// the store runs. Each: the save at hand fails (storage), what was acknowledged before stays and
// is readable, and the store goes on.

/// A scene of about `bytes` bytes (several pages: each save takes real room).
std::string scene_of(std::size_t bytes, int seed) {
    std::string pad(bytes, 'a');
    for (std::size_t i = 0; i < pad.size(); ++i)
        pad[i] = static_cast<char>('a' + (i * 7 + static_cast<std::size_t>(seed)) % 26);
    return fmt::format(R"({{"seed":{},"pad":"{}"}})", seed, pad);
}

/// Saves bookmarks of ~24 KB until one fails (at most `max`); returns the acknowledged ones and
/// the failure.
std::pair<std::vector<Bookmark>, std::optional<BookmarkError>> fill(BookmarkStore& store, int max) {
    std::vector<Bookmark> acked;
    for (int i = 0; i < max; ++i) {
        Bookmark b = make("s", "d", fmt::format("fill {}", i));
        b.scene_json = scene_of(24 * 1024, i);
        auto r = store.save_sync(b);
        if (!r)
            return {std::move(acked), r.error()};
        acked.push_back(*r);
    }
    return {std::move(acked), std::nullopt};
}

/// Every acknowledged bookmark is there, whole.
void expect_all_there(BookmarkStore& store, const std::vector<Bookmark>& acked) {
    for (const Bookmark& b : acked)
        EXPECT_EQ(found(store, b.id), std::optional<Bookmark>(b)) << b.name;
}

/// A tmpfs of `bytes` on `dir` (root only: mount(2) needs CAP_SYS_ADMIN), unmounted when it
/// goes.
class SmallTmpfs {
  public:
    SmallTmpfs(const fs::path& dir, std::size_t bytes) : dir_(dir) {
        fs::create_directories(dir_);
        const std::string opts = fmt::format("size={},mode=0700", bytes);
        if (::mount("tmpfs", dir_.c_str(), "tmpfs", MS_NOSUID | MS_NODEV, opts.c_str()) == 0)
            mounted_ = true;
        else
            error_ = std::strerror(errno);
    }
    ~SmallTmpfs() {
        if (mounted_)
            ::umount2(dir_.c_str(), MNT_DETACH);
    }
    SmallTmpfs(const SmallTmpfs&) = delete;
    SmallTmpfs& operator=(const SmallTmpfs&) = delete;
    bool mounted() const { return mounted_; }
    const std::string& error() const { return error_; }
    std::string file(const std::string& name) const { return (dir_ / name).string(); }

  private:
    fs::path dir_;
    bool mounted_ = false;
    std::string error_;
};

TEST(BookmarkStore, FullFileSystemFailsTheSaveKeepsTheRestAndRecovers) {
    // A real ENOSPC: a 1 MiB tmpfs, filled by the bookmarks themselves. Where mount(2) is not
    // allowed (not root), FullDatabaseCapFailsTheSave... covers the same path through SQLite's
    // PRAGMA max_page_count, which fails with the same SQLITE_FULL.
    TempDir dir;
    SmallTmpfs small(dir.path() / "small", 1024 * 1024);
    if (!small.mounted())
        GTEST_SKIP() << "cannot mount a tmpfs here (" << small.error()
                     << "); FullDatabaseCapFailsTheSaveKeepsTheRestAndRecovers covers the path";
    const std::string path = small.file("bookmarks.db");
    const std::string filler = small.file("filler");
    {
        std::ofstream f(filler, std::ios::binary);
        const std::string block(64 * 1024, 'f');
        for (int i = 0; i < 3; ++i)
            f << block;
        ASSERT_TRUE(f.good());
    }
    std::vector<Bookmark> acked;
    {
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        auto [saved, failure] = fill(*store, 200);
        acked = std::move(saved);
        ASSERT_TRUE(failure) << "a 1 MiB file system held " << acked.size() << " saves of 24 KB";
        EXPECT_GT(acked.size(), 3u);
        EXPECT_EQ(failure->kind, BookmarkErrorKind::storage) << *failure;
        EXPECT_NE(failure->message.find("full"), std::string::npos) << *failure;
        EXPECT_NE(failure->message.find(path), std::string::npos) << *failure;
        // Reads go on; nothing acknowledged is lost; the failed one left nothing.
        expect_all_there(*store, acked);
        auto all = store->list_sync({.limit = 1000});
        ASSERT_TRUE(all) << all.error();
        EXPECT_EQ(all->size(), acked.size());
        // Room again: the store saves again, without a restart.
        fs::remove(filler);
        Bookmark b = make("s", "d", "after the disk was freed");
        b.scene_json = scene_of(24 * 1024, 999);
        auto again = store->save_sync(b);
        ASSERT_TRUE(again) << again.error();
        acked.push_back(*again);
        EXPECT_EQ(store->integrity_check_sync(), "ok");
    }
    auto store = open_or_fail(path);
    ASSERT_TRUE(store);
    EXPECT_EQ(store->integrity_check_sync(), "ok");
    expect_all_there(*store, acked);
}

TEST(BookmarkStore, FullDatabaseCapFailsTheSaveKeepsTheRestAndRecovers) {
    // BookmarkLimits::max_db_bytes (PRAGMA max_page_count): SQLITE_FULL as from a full disk,
    // without root.
    TempDir dir;
    const std::string path = dir.file("b.db");
    BookmarkLimits capped;
    capped.max_db_bytes = 256 * 1024;
    std::vector<Bookmark> acked;
    {
        auto s = BookmarkStore::open(path, capped);
        ASSERT_TRUE(s) << s.error();
        auto& store = *s;
        auto [saved, failure] = fill(*store, 200);
        acked = std::move(saved);
        ASSERT_TRUE(failure) << "a 256 KiB cap held " << acked.size() << " saves of 24 KB";
        EXPECT_GT(acked.size(), 3u);
        EXPECT_LT(acked.size(), 11u);
        EXPECT_EQ(failure->kind, BookmarkErrorKind::storage) << *failure;
        EXPECT_NE(failure->message.find("full"), std::string::npos) << *failure;
        expect_all_there(*store, acked);
        // Removing two makes room for one, on the same connection.
        ASSERT_EQ(store->remove_sync(acked[0].id), true);
        ASSERT_EQ(store->remove_sync(acked[1].id), true);
        acked.erase(acked.begin(), acked.begin() + 2);
        Bookmark b = make("s", "d", "in the freed pages");
        b.scene_json = scene_of(24 * 1024, 999);
        auto again = store->save_sync(b);
        ASSERT_TRUE(again) << again.error();
        acked.push_back(*again);
    }
    auto store = open_or_fail(path);  // no cap
    ASSERT_TRUE(store);
    EXPECT_EQ(store->integrity_check_sync(), "ok");
    expect_all_there(*store, acked);
    auto all = store->list_sync({.limit = 1000});
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), acked.size());
}

/// The files in `dir` whose names start with `prefix`.
std::vector<fs::path> files_starting(const fs::path& dir, const std::string& prefix) {
    std::vector<fs::path> out;
    for (const auto& e : fs::directory_iterator(dir))
        if (e.path().filename().string().starts_with(prefix))
            out.push_back(e.path());
    return out;
}

TEST(BookmarkStore, FileRemovedOrReplacedWhileRunningRefusesSavesAndRescuesTheBookmarks) {
    for (const bool replace : {false, true}) {
        SCOPED_TRACE(replace ? "replaced by another database" : "removed");
        TempDir dir;
        const std::string path = dir.file("b.db");
        std::vector<Bookmark> acked;
        {
            auto store = open_or_fail(path);
            ASSERT_TRUE(store);
            for (int i = 0; i < 3; ++i) {
                auto b = store->save_sync(make("s", "d", fmt::format("kept {}", i)));
                ASSERT_TRUE(b) << b.error();
                acked.push_back(*b);
            }
            // The -wal and -shm files stay, as after `rm bookmarks.db`.
            if (replace) {
                const std::string other = dir.file("other.db");
                {
                    auto o = open_or_fail(other);
                    ASSERT_TRUE(o);
                    ASSERT_TRUE(o->save_sync(make("x", "d", "the other one")));
                }
                fs::rename(other, path);
            } else {
                fs::remove(path);
            }
            // Saves would go to an inode that is gone at the next start: refused, for good.
            for (int i = 0; i < 2; ++i) {
                auto r = store->save_sync(make("s", "d", "lost?"));
                ASSERT_FALSE(r) << "saved into a removed file";
                EXPECT_EQ(r.error().kind, BookmarkErrorKind::storage);
                for (const char* word :
                     {"removed or replaced", "until the server restarts", "copied to"})
                    EXPECT_NE(r.error().message.find(word), std::string::npos)
                        << word << ": " << r.error();
            }
            auto removed = store->remove_sync(acked[0].id);
            EXPECT_FALSE(removed);
            // Reads go on, from the file the store has open.
            expect_all_there(*store, acked);
            auto all = store->list_sync({});
            ASSERT_TRUE(all);
            EXPECT_EQ(all->size(), acked.size());
        }
        // What was acknowledged is in the rescued copy.
        const auto rescued = files_starting(dir.path(), "b.db.rescued-");
        ASSERT_EQ(rescued.size(), 1u);
        {
            auto store = open_or_fail(rescued[0].string());
            ASSERT_TRUE(store);
            EXPECT_EQ(store->integrity_check_sync(), "ok");
            expect_all_there(*store, acked);
            auto all = store->list_sync({});
            ASSERT_TRUE(all);
            EXPECT_EQ(all->size(), acked.size());
        }
        if (replace) {
            auto store = open_or_fail(path);  // the replacement is untouched
            ASSERT_TRUE(store);
            auto all = store->list_sync({});
            ASSERT_TRUE(all);
            EXPECT_EQ(names(*all), std::vector<std::string>{"the other one"});
        } else {
            EXPECT_FALSE(fs::exists(path)) << "the store made a new file at the path";
        }
        // The old WAL (still named PATH-wal) was emptied: a restart sees the file at the path
        // alone, not the old frames replayed over it.
        if (fs::exists(path + "-wal")) {
            EXPECT_EQ(fs::file_size(path + "-wal"), 0u);
        }
        if (!replace) {
            auto store = open_or_fail(path);
            ASSERT_TRUE(store);
            EXPECT_EQ(store->integrity_check_sync(), "ok");
            auto all = store->list_sync({});
            ASSERT_TRUE(all);
            EXPECT_TRUE(all->empty()) << all->size() << " bookmarks in a new file";
        }
    }
}

TEST(BookmarkStore, FileRemovedThenClosedIsRescuedAtClose) {
    TempDir dir;
    const std::string path = dir.file("b.db");
    std::vector<Bookmark> acked;
    {
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        for (int i = 0; i < 2; ++i)
            acked.push_back(saved_or_fail(*store, make("s", "d", fmt::format("kept {}", i))));
        fs::remove(path);
    }  // no job after the removal: the close notices it
    const auto rescued = files_starting(dir.path(), "b.db.rescued-");
    ASSERT_EQ(rescued.size(), 1u);
    auto store = open_or_fail(rescued[0].string());
    ASSERT_TRUE(store);
    expect_all_there(*store, acked);
}

/// chattr +i on files (FS_IMMUTABLE_FL: no write, even through a descriptor already open, even
/// for root), cleared again when it goes.
class Immutable {
  public:
    explicit Immutable(std::vector<std::string> paths) {
        for (auto& p : paths) {
            if (auto err = set(p, true)) {
                error_ = p + ": " + *err;
                break;
            }
            set_.push_back(std::move(p));
        }
    }
    ~Immutable() { clear(); }
    Immutable(const Immutable&) = delete;
    Immutable& operator=(const Immutable&) = delete;
    bool ok() const { return error_.empty(); }
    const std::string& error() const { return error_; }
    void clear() {
        for (const auto& p : set_)
            EXPECT_EQ(set(p, false), std::nullopt) << p;
        set_.clear();
    }

  private:
    static std::optional<std::string> set(const std::string& path, bool on) {
        const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
        if (fd < 0)
            return std::string(std::strerror(errno));
        std::optional<std::string> err;
        int flags = 0;
        if (ioctl(fd, FS_IOC_GETFLAGS, &flags) != 0) {
            err = std::string("FS_IOC_GETFLAGS: ") + std::strerror(errno);
        } else {
            flags = on ? (flags | FS_IMMUTABLE_FL) : (flags & ~FS_IMMUTABLE_FL);
            if (ioctl(fd, FS_IOC_SETFLAGS, &flags) != 0)
                err = std::string("FS_IOC_SETFLAGS: ") + std::strerror(errno);
        }
        ::close(fd);
        return err;
    }
    std::vector<std::string> set_;
    std::string error_;
};

TEST(BookmarkStore, FileMadeUnwritableWhileRunningFailsSavesAndReadsGoOn) {
    // chmod does not stop a process that has the file open (ChmodWhileRunning... below), and a
    // read-only remount is refused by the kernel while a file is open for writing. What does
    // stop the writes of a running store is the immutable flag (chattr +i): every write fails
    // with EPERM, for root too, as it would on a disk that turned read-only under I/O errors.
    TempDir dir;
    const std::string path = dir.file("b.db");
    auto store = open_or_fail(path);
    ASSERT_TRUE(store);
    std::vector<Bookmark> acked;
    for (int i = 0; i < 3; ++i)
        acked.push_back(saved_or_fail(*store, make("s", "d", fmt::format("kept {}", i))));
    {
        Immutable frozen({path, path + "-wal"});
        if (!frozen.ok())
            GTEST_SKIP() << "cannot set the immutable flag here (" << frozen.error()
                         << "): it needs CAP_LINUX_IMMUTABLE and a file system with the flag";
        for (int i = 0; i < 2; ++i) {
            auto r = store->save_sync(make("s", "d", "refused"));
            ASSERT_FALSE(r) << "saved into an immutable file";
            EXPECT_EQ(r.error().kind, BookmarkErrorKind::storage) << r.error();
            EXPECT_NE(r.error().message.find("I/O"), std::string::npos) << r.error();
        }
        expect_all_there(*store, acked);
        auto all = store->list_sync({});
        ASSERT_TRUE(all) << all.error();
        EXPECT_EQ(all->size(), acked.size());
    }
    // Writable again: saves go on without a restart.
    auto again = store->save_sync(make("s", "d", "after"));
    ASSERT_TRUE(again) << again.error();
    acked.push_back(*again);
    store.reset();
    store = open_or_fail(path);
    ASSERT_TRUE(store);
    EXPECT_EQ(store->integrity_check_sync(), "ok");
    expect_all_there(*store, acked);
    auto all = store->list_sync({});
    ASSERT_TRUE(all);
    EXPECT_EQ(all->size(), acked.size());
}

TEST(BookmarkStore, ChmodWhileRunningDoesNotStopSavesAndTheyStayDurable) {
    // What really happens (for root and any other user): the store's descriptors were opened
    // for writing, and permissions are checked at open(2) only. So saves go on, and what they
    // acknowledge is on disk.
    TempDir dir;
    const std::string path = dir.file("b.db");
    std::vector<Bookmark> acked;
    {
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        acked.push_back(saved_or_fail(*store, make("s", "d", "before")));
        for (const std::string& p : {path, path + "-wal", path + "-shm"})
            fs::permissions(p,
                            fs::perms::owner_read | fs::perms::group_read | fs::perms::others_read);
        fs::permissions(dir.path(), fs::perms::owner_read | fs::perms::owner_exec);
        for (int i = 0; i < 2; ++i) {
            auto b = store->save_sync(make("s", "d", fmt::format("after chmod {}", i)));
            ASSERT_TRUE(b) << b.error();
            acked.push_back(*b);
        }
        fs::permissions(dir.path(), fs::perms::owner_all);
    }
    fs::permissions(path, fs::perms::owner_read | fs::perms::owner_write);
    auto store = open_or_fail(path);
    ASSERT_TRUE(store);
    EXPECT_EQ(store->integrity_check_sync(), "ok");
    expect_all_there(*store, acked);
}

// ---------------------------------------------------------------------------------------------
// Crash test: a child process saves bookmarks in a loop and reports each id from the save
// callback (after COMMIT) over a pipe; the parent SIGKILLs it mid-loop and checks that every
// acknowledged bookmark is in the reopened database, whole, and that the file is intact.

struct Ack {
    std::int64_t id;
    std::int64_t index;
};
static_assert(sizeof(Ack) <= PIPE_BUF, "one write per ack, so that acks never interleave");

/// The bookmark a child saves as number `index` (deterministic, so the parent can check it).
Bookmark crash_bookmark(std::int64_t index) {
    Bookmark b;
    b.session = "crash";
    b.dataset = fmt::format("ds-{}", index % 4);
    b.name = fmt::format("bookmark {}", index);
    // A few hundred bytes to a few pages, so that commits span several pages now and then.
    const auto pad = static_cast<std::size_t>(100 + (index * 977) % 9000);
    b.scene_json = fmt::format(R"({{"i":{},"pad":"{}"}})", index,
                               std::string(pad, static_cast<char>('a' + index % 26)));
    b.created_by = "crash-child";
    b.created_at_ms = 1'700'000'000'000 + index;
    return b;
}

/// The child: only the store, then _exit (never returns to gtest).
[[noreturn]] void crash_child(const std::string& path, int fd, std::int64_t first_index) {
    auto store = BookmarkStore::open(path);
    if (!store)
        _exit(3);
    for (std::int64_t i = first_index;; ++i) {
        while ((*store)->queued() > 4)
            std::this_thread::yield();
        (*store)->save(crash_bookmark(i), [fd, i](std::expected<Bookmark, BookmarkError> r) {
            if (!r)
                _exit(4);
            const Ack a{r->id, i};
            if (write(fd, &a, sizeof a) != static_cast<ssize_t>(sizeof a))
                _exit(5);
        });
    }
}

/// Reads one ack; false at end of file. Fails the test after a timeout or a short read.
bool read_ack(int fd, Ack& a, int timeout_ms) {
    auto* p = reinterpret_cast<char*>(&a);
    std::size_t got = 0;
    while (got < sizeof a) {
        pollfd pfd{fd, POLLIN, 0};
        const int n = poll(&pfd, 1, timeout_ms);
        if (n == 0) {
            ADD_FAILURE() << "no ack from the child within " << timeout_ms << " ms";
            return false;
        }
        if (n < 0) {
            if (errno == EINTR)
                continue;
            ADD_FAILURE() << "poll failed";
            return false;
        }
        const ssize_t r = read(fd, p + got, sizeof a - got);
        if (r < 0 && errno == EINTR)
            continue;
        if (r <= 0) {
            if (got != 0)
                ADD_FAILURE() << "a partial ack (" << got << " bytes)";
            return false;
        }
        got += static_cast<std::size_t>(r);
    }
    return true;
}

/// Threads of this process (Linux).
int thread_count() {
    std::error_code ec;
    int n = 0;
    for (auto it = fs::directory_iterator("/proc/self/task", ec);
         !ec && it != fs::directory_iterator(); it.increment(ec))
        ++n;
    return n;
}

/// Threads before main: the shared libraries' own (the Debug build pulls in OpenImageIO's
/// dependencies, and liblog4cplus starts an idle pool of 4 at load time). Those wait on a condition
/// variable and hold no lock, so a fork() child is safe; threads of this binary must be gone.
const int kThreadsAtStart = thread_count();

TEST(BookmarkStore, AcknowledgedSavesSurviveSigkill) {
    // fork() wants a parent without busy threads: every store here is closed (its thread joined)
    // before the next fork, and gtest runs no threads of its own.
    TempDir dir;
    const std::string path = dir.file("crash/bookmarks.db");
    // How many acks to wait for before the kill, and how long to wait after that (µs).
    const struct {
        int acks;
        int delay_us;
    } rounds[] = {{1, 0}, {7, 300}, {40, 0}, {120, 1500}, {3, 50}, {250, 700}};
    std::vector<Ack> acked;  // over all rounds: each round reopens the same file
    for (std::size_t round = 0; round < std::size(rounds); ++round) {
        SCOPED_TRACE(::testing::Message() << "round " << round);
        ASSERT_EQ(thread_count(), kThreadsAtStart) << "a thread of this binary is still running";
        int fds[2];
        ASSERT_EQ(pipe(fds), 0);
        const pid_t pid = fork();
        ASSERT_GE(pid, 0);
        if (pid == 0) {
            close(fds[0]);
            crash_child(path, fds[1], static_cast<std::int64_t>(round) * 1'000'000);
        }
        close(fds[1]);
        const std::size_t before = acked.size();
        Ack a{};
        int seen = 0;
        while (seen < rounds[round].acks && read_ack(fds[0], a, 30'000)) {
            acked.push_back(a);
            ++seen;
        }
        if (rounds[round].delay_us > 0)
            usleep(static_cast<useconds_t>(rounds[round].delay_us));
        kill(pid, SIGKILL);
        int status = 0;
        ASSERT_EQ(waitpid(pid, &status, 0), pid);
        // Acks written before the kill are acknowledged too.
        while (read_ack(fds[0], a, 30'000))
            acked.push_back(a);
        close(fds[0]);
        ASSERT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL)
            << "the child ended by itself, status " << status;
        ASSERT_EQ(seen, rounds[round].acks);

        // Checked first with a plain connection (it recovers the WAL), then through the store.
        {
            RawDb raw(path);
            EXPECT_EQ(raw.text("PRAGMA integrity_check"), "ok");
        }
        auto store = open_or_fail(path);
        ASSERT_TRUE(store);
        EXPECT_EQ(store->integrity_check_sync(), "ok");
        std::set<std::int64_t> ids;
        for (const Ack& ack : acked) {
            ids.insert(ack.id);
            auto got = store->get_sync(ack.id);
            ASSERT_TRUE(got) << got.error();
            ASSERT_TRUE(got->has_value()) << "acknowledged id " << ack.id << " is missing";
            Bookmark want = crash_bookmark(ack.index);
            want.id = ack.id;
            EXPECT_EQ(**got, want);
        }
        EXPECT_EQ(ids.size(), acked.size()) << "an id was acknowledged twice";
        auto all = store->list_sync({.session = "crash", .limit = 1'000'000});
        ASSERT_TRUE(all);
        EXPECT_GE(all->size(), acked.size());  // commits not yet acknowledged may be there too
        std::cout << fmt::format(
            "[ round {} ] killed after {} acks (+{} after the kill signal); "
            "{} acked in all, {} rows\n",
            round, seen, acked.size() - before - seen, acked.size(), all->size());
    }  // the store closes here, before the next fork
}

}  // namespace
}  // namespace tc
