// tensorcast datasets: what the server offers (from its welcome).

#include <fmt/format.h>

#include <algorithm>
#include <iostream>

#include "cli_common.hpp"
#include "commands.hpp"

namespace tc::cli {

namespace po = boost::program_options;
using nlohmann::json;

int datasets_main(int argc, char** argv) {
    constexpr std::string_view kCmd = "datasets";
    ConnectOptions conn;
    bool as_json = false;
    po::options_description opts("datasets options");
    opts.add_options()("help,h", "show this help")(
        "json", po::bool_switch(&as_json),
        "print a JSON array of {\"id\", \"title\"} instead of a table");
    add_connect_options(opts, conn);
    po::variables_map vm;
    if (auto done = parse_command_line(
            kCmd, argc, argv, opts, vm,
            {std::string(
                 "Usage: tensorcast datasets [options]\n\n"
                 "Lists the datasets the server offers (ids for --dataset and the script's\n"
                 "load step) with their titles, and the server and its renderer.\n\n"
                 "Example:\n"
                 "  tensorcast datasets --server wss://dti.example.org:8700 --ca ca.pem\n\n"),
             ""}))
        return *done;
    auto c = Connection::open(conn, std::string(kCmd));
    if (!c)
        return report(kCmd, c.error());
    const auto& w = (*c)->welcome();
    if (as_json) {
        json list = json::array();
        for (const auto& d : w.datasets)
            list.push_back({{"id", d.id}, {"title", d.title}});
        std::cout << list.dump(2) << "\n";
    } else {
        std::size_t width = 2;
        for (const auto& d : w.datasets)
            width = std::max(width, d.id.size());
        std::cout << fmt::format("{:<{}}  {}\n", "id", width, "title");
        for (const auto& d : w.datasets)
            std::cout << fmt::format("{:<{}}  {}\n", d.id, width, d.title);
        std::cerr << fmt::format("{} dataset(s) on {} ({}, renderer {}; you are {}, {})\n",
                                 w.datasets.size(), conn.server, w.server, w.renderer, w.user,
                                 w.role);
    }
    (*c)->ws().close();
    return kExitOk;
}

}  // namespace tc::cli
