#include "net/bookmarks.hpp"

#include <fmt/format.h>
#include <gtest/gtest.h>
#include <poll.h>
#include <signal.h>
#include <sqlite3.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <climits>
#include <cstdlib>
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

namespace {

namespace fs = std::filesystem;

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
    /// The first column of every row, joined by newlines.
    std::string text(const char* sql) {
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
            const unsigned char* t = sqlite3_column_text(s, 0);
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

    std::promise<std::pair<std::expected<Bookmark, std::string>, std::thread::id>> saved;
    store->save(make("s", "d", "async"), [&](std::expected<Bookmark, std::string> r) {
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
        EXPECT_EQ(raw.text("PRAGMA user_version"), "1");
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
        EXPECT_NE(r.error().find(word), std::string::npos) << r.error();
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
    store->save(make("s", "d", "inline"), [&](std::expected<Bookmark, std::string> r) {
        got.set_value(store->get_sync(r ? r->id : -1));  // would deadlock if it queued
    });
    auto g = got.get_future().get();
    ASSERT_TRUE(g && g->has_value());
    EXPECT_EQ((*g)->name, "inline");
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
                        errors.push_back(r.error());
                } else {
                    store->save(std::move(b), [&](std::expected<Bookmark, std::string> r) {
                        std::lock_guard lock(m);
                        if (r)
                            saved.push_back(*r);
                        else
                            errors.push_back(r.error());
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
        (*store)->save(crash_bookmark(i), [fd, i](std::expected<Bookmark, std::string> r) {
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
