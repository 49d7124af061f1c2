#include "codec/png_writer.hpp"

#include <fmt/format.h>
#include <libdeflate.h>
#include <zlib.h>

#include <algorithm>
#include <array>
#include <climits>
#include <cstring>
#include <span>
#include <system_error>
#include <thread>

namespace tc::png {

std::string_view to_string(Filter f) {
    switch (f) {
        case Filter::none:
            return "none";
        case Filter::sub:
            return "sub";
        case Filter::up:
            return "up";
        case Filter::average:
            return "average";
        case Filter::paeth:
            return "paeth";
        case Filter::adaptive:
            return "adaptive";
    }
    return "?";
}

std::string_view to_string(Deflater d) {
    return d == Deflater::libdeflate ? "libdeflate" : "zlib";
}

std::string_view to_string(Strategy s) {
    switch (s) {
        case Strategy::standard:
            return "default";
        case Strategy::filtered:
            return "filtered";
        case Strategy::rle:
            return "rle";
        case Strategy::huffman:
            return "huffman";
    }
    return "?";
}

namespace {

using Bytes = std::vector<std::uint8_t>;

// ---- row filters ---------------------------------------------------------------------------

inline std::uint8_t paeth_predictor(int a, int b, int c) {
    const int pa = std::abs(b - c);
    const int pb = std::abs(a - c);
    const int pc = std::abs(a + b - 2 * c);
    return static_cast<std::uint8_t>((pa <= pb && pa <= pc) ? a : (pb <= pc ? b : c));
}

/// out[0] = the filter type, out[1..n] the filtered bytes of `cur` (n bytes, bpp per pixel);
/// `prev` is the previous raw row, zeros for the first.
void filter_row(Filter f, const std::uint8_t* __restrict cur, const std::uint8_t* __restrict prev,
                std::size_t n, std::size_t bpp, std::uint8_t* __restrict out) {
    std::uint8_t* o = out + 1;
    switch (f) {
        case Filter::none:
            out[0] = 0;
            std::memcpy(o, cur, n);
            return;
        case Filter::sub:
            out[0] = 1;
            std::memcpy(o, cur, bpp);
            for (std::size_t i = bpp; i < n; ++i)
                o[i] = static_cast<std::uint8_t>(cur[i] - cur[i - bpp]);
            return;
        case Filter::up:
            out[0] = 2;
            for (std::size_t i = 0; i < n; ++i)
                o[i] = static_cast<std::uint8_t>(cur[i] - prev[i]);
            return;
        case Filter::average:
            out[0] = 3;
            for (std::size_t i = 0; i < bpp; ++i)
                o[i] = static_cast<std::uint8_t>(cur[i] - (prev[i] >> 1));
            for (std::size_t i = bpp; i < n; ++i)
                o[i] = static_cast<std::uint8_t>(cur[i] - ((cur[i - bpp] + prev[i]) >> 1));
            return;
        case Filter::paeth:
            out[0] = 4;
            for (std::size_t i = 0; i < bpp; ++i)  // no left neighbour: the predictor is `up`
                o[i] = static_cast<std::uint8_t>(cur[i] - prev[i]);
            for (std::size_t i = bpp; i < n; ++i)
                o[i] = static_cast<std::uint8_t>(
                    cur[i] - paeth_predictor(cur[i - bpp], prev[i], prev[i - bpp]));
            return;
        case Filter::adaptive:
            break;  // handled by the caller
    }
}

/// Sum of the filtered bytes' magnitudes as signed bytes.
std::uint64_t signed_magnitude(const std::uint8_t* p, std::size_t n) {
    std::uint64_t s = 0;
    for (std::size_t i = 0; i < n; ++i)
        s += p[i] < 128 ? p[i] : 256u - p[i];
    return s;
}

/// Drops the alpha bytes of `w` RGBA pixels (4 bytes copied per pixel, 3 kept: the fourth is
/// overwritten by the next pixel, the last pixel copies 3).
void drop_alpha(const std::uint8_t* __restrict src, std::size_t w, std::uint8_t* __restrict dst) {
    std::size_t x = 0;
    for (; x + 1 < w; ++x)
        std::memcpy(dst + 3 * x, src + 4 * x, 4);
    std::memcpy(dst + 3 * x, src + 4 * x, 3);
}

/// Per-thread rows: a filtered RGBA row, the adaptive filter's candidates, a row of zeros.
struct RowScratch {
    Bytes rgba, zeros, candidates;
};

/// Filters rows [y0, y1) of the image into `out`, (1 + n) bytes per row, n = width * 4, or
/// width * 3 when `rgb` (alpha dropped). Every PNG filter predicts a byte from the same channel
/// of neighbouring pixels, so the RGB rows are the RGBA rows filtered with 4 bytes per pixel,
/// alpha dropped afterwards: the filters run on the image's rows in place.
void filter_rows(const Image& img, bool rgb, Filter f, int y0, int y1, std::uint8_t* out) {
    thread_local RowScratch rs;
    const std::size_t w = static_cast<std::size_t>(img.width);
    const std::size_t n4 = w * 4;
    const std::size_t n = rgb ? w * 3 : n4;
    if (rs.zeros.size() < n4)
        rs.zeros.assign(n4, 0);
    if (rgb && rs.rgba.size() < n4 + 1)
        rs.rgba.resize(n4 + 1);
    if (f == Filter::adaptive && rs.candidates.size() < 5 * (n + 1))
        rs.candidates.resize(5 * (n + 1));
    auto src_row = [&](int y) { return img.rgba.data() + static_cast<std::size_t>(y) * n4; };
    // One filter into `o` (1 + n bytes).
    auto filter_into = [&](Filter g, const std::uint8_t* cur, const std::uint8_t* prev,
                           std::uint8_t* o) {
        if (!rgb) {
            filter_row(g, cur, prev, n4, 4, o);
        } else if (g == Filter::none) {
            o[0] = 0;
            drop_alpha(cur, w, o + 1);
        } else {
            filter_row(g, cur, prev, n4, 4, rs.rgba.data());
            o[0] = rs.rgba[0];
            drop_alpha(rs.rgba.data() + 1, w, o + 1);
        }
    };
    for (int y = y0; y < y1; ++y) {
        const std::uint8_t* cur = src_row(y);
        const std::uint8_t* prev = y > 0 ? src_row(y - 1) : rs.zeros.data();
        std::uint8_t* o = out + static_cast<std::size_t>(y - y0) * (n + 1);
        if (f != Filter::adaptive) {
            filter_into(f, cur, prev, o);
            continue;
        }
        std::uint64_t best = UINT64_MAX;
        std::size_t best_k = 0;
        for (std::size_t k = 0; k < 5; ++k) {
            std::uint8_t* c = rs.candidates.data() + k * (n + 1);
            filter_into(static_cast<Filter>(k), cur, prev, c);
            const std::uint64_t m = signed_magnitude(c + 1, n);
            if (m < best) {
                best = m;
                best_k = k;
            }
        }
        std::memcpy(o, rs.candidates.data() + best_k * (n + 1), n + 1);
    }
}

bool all_opaque(const Image& img) {
    const std::size_t w = static_cast<std::size_t>(img.width);
    const std::uint8_t* p = img.rgba.data();
    for (int y = 0; y < img.height; ++y, p += 4 * w) {
        std::uint32_t acc = 0xFFFFFFFFu;  // AND of the row's pixels as words
        for (std::size_t x = 0; x < w; ++x) {
            std::uint32_t v;
            std::memcpy(&v, p + 4 * x, 4);
            acc &= v;
        }
        std::uint8_t bytes[4];
        std::memcpy(bytes, &acc, 4);
        if (bytes[3] != 255)
            return false;
    }
    return true;
}

// ---- deflate -------------------------------------------------------------------------------

/// Per-thread buffers and libdeflate compressors, reused from frame to frame.
struct Scratch {
    Bytes filtered, compressed;
    std::vector<Bytes> strips;
    std::array<libdeflate_compressor*, 13> compressors{};
    Scratch() = default;
    Scratch(const Scratch&) = delete;
    Scratch& operator=(const Scratch&) = delete;
    ~Scratch() {
        for (auto* c : compressors)
            if (c)
                libdeflate_free_compressor(c);
    }
};

Scratch& scratch() {
    thread_local Scratch s;
    return s;
}

int zlib_strategy(Strategy s) {
    switch (s) {
        case Strategy::filtered:
            return Z_FILTERED;
        case Strategy::rle:
            return Z_RLE;
        case Strategy::huffman:
            return Z_HUFFMAN_ONLY;
        case Strategy::standard:
            break;
    }
    return Z_DEFAULT_STRATEGY;
}

/// Deflates `in` through an initialised stream into `out` (resized to fit), ending with
/// `flush` (Z_FINISH, or Z_FULL_FLUSH for a strip that others follow).
std::expected<std::size_t, std::string> run_deflate(z_stream& zs, std::span<const std::uint8_t> in,
                                                    Bytes& out, int flush) {
    // deflateBound covers Z_FINISH; a full flush adds an empty stored block (5 bytes) and up to
    // a byte of padding.
    const std::size_t cap = deflateBound(&zs, static_cast<uLong>(in.size())) + 16;
    if (out.size() < cap)
        out.resize(cap);
    zs.next_in = const_cast<Bytef*>(in.data());  // zlib's API is not const-correct
    zs.next_out = out.data();
    std::size_t in_left = in.size();
    std::size_t out_left = cap;
    constexpr std::size_t kStep = 1u << 30;  // avail_in and avail_out are 32-bit
    for (;;) {
        zs.avail_in = static_cast<uInt>(std::min(in_left, kStep));
        zs.avail_out = static_cast<uInt>(std::min(out_left, kStep));
        const uInt in0 = zs.avail_in, out0 = zs.avail_out;
        const bool last_in = in_left <= kStep;
        const int rc = deflate(&zs, last_in ? flush : Z_NO_FLUSH);
        in_left -= in0 - zs.avail_in;
        out_left -= out0 - zs.avail_out;
        if (rc == Z_STREAM_END)
            break;
        if (rc != Z_OK && rc != Z_BUF_ERROR)
            return std::unexpected(fmt::format("png: deflate failed ({})", rc));
        if (last_in && in_left == 0 && flush != Z_FINISH && zs.avail_out > 0)
            break;  // flushed
        if (out_left == 0 || (in0 == zs.avail_in && out0 == zs.avail_out))
            return std::unexpected(std::string("png: deflate output exceeded its bound"));
    }
    return cap - out_left;
}

std::expected<std::size_t, std::string> zlib_compress(std::span<const std::uint8_t> in, Bytes& out,
                                                      int level, Strategy strategy, bool raw_strip,
                                                      bool final) {
    z_stream zs{};
    if (deflateInit2(&zs, level, Z_DEFLATED, raw_strip ? -15 : 15, 8, zlib_strategy(strategy)) !=
        Z_OK)
        return std::unexpected(std::string("png: deflateInit2 failed"));
    auto r = run_deflate(zs, in, out, final ? Z_FINISH : Z_FULL_FLUSH);
    deflateEnd(&zs);
    return r;
}

// The checksums through libdeflate (vectorised: several times zlib's speed), the same values.
std::uint32_t adler(std::span<const std::uint8_t> in) {
    return libdeflate_adler32(1, in.data(), in.size());
}

std::uint32_t crc(const std::uint8_t* p, std::size_t n) {
    return libdeflate_crc32(0, p, n);
}

// ---- the container -------------------------------------------------------------------------

void put32(Bytes& out, std::uint32_t v) {
    out.push_back(static_cast<std::uint8_t>(v >> 24));
    out.push_back(static_cast<std::uint8_t>(v >> 16));
    out.push_back(static_cast<std::uint8_t>(v >> 8));
    out.push_back(static_cast<std::uint8_t>(v));
}

/// Appends the concatenation of `pieces` as IDAT chunks (each at most 2^31 - 1 bytes).
void append_idat(Bytes& out, std::span<const std::span<const std::uint8_t>> pieces) {
    constexpr std::size_t kMaxChunk = 0x7FFFFFFF;
    std::size_t chunk_start = 0;  // offset of the open chunk's length field
    bool open = false;
    auto open_chunk = [&] {
        chunk_start = out.size();
        put32(out, 0);
        out.insert(out.end(), {'I', 'D', 'A', 'T'});
        open = true;
    };
    auto close_chunk = [&] {
        const std::size_t len = out.size() - chunk_start - 8;
        for (int i = 0; i < 4; ++i)
            out[chunk_start + static_cast<std::size_t>(i)] =
                static_cast<std::uint8_t>(len >> (24 - 8 * i));
        const std::uint8_t* type = out.data() + chunk_start + 4;
        put32(out, crc(type, len + 4));
        open = false;
    };
    open_chunk();
    for (auto piece : pieces) {
        while (!piece.empty()) {
            if (!open)
                open_chunk();
            const std::size_t room = kMaxChunk - (out.size() - chunk_start - 8);
            const std::size_t take = std::min(room, piece.size());
            out.insert(out.end(), piece.begin(), piece.begin() + static_cast<std::ptrdiff_t>(take));
            piece = piece.subspan(take);
            if (take == room)
                close_chunk();
        }
    }
    if (open)
        close_chunk();
}

Bytes assemble(const Image& img, bool rgb, std::span<const std::span<const std::uint8_t>> zlib) {
    std::size_t total = 8 + 25 + 12;
    for (auto p : zlib)
        total += p.size();
    total += 12 * (total / 0x7FFFFFFF + 1);
    Bytes out;
    out.reserve(total);
    out.insert(out.end(), {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'});
    put32(out, 13);
    const std::size_t ihdr = out.size();
    out.insert(out.end(), {'I', 'H', 'D', 'R'});
    put32(out, static_cast<std::uint32_t>(img.width));
    put32(out, static_cast<std::uint32_t>(img.height));
    // bit depth 8, colour type 2 (RGB) or 6 (RGBA), deflate, adaptive filtering, no interlace
    out.insert(out.end(), {8, static_cast<std::uint8_t>(rgb ? 2 : 6), 0, 0, 0});
    put32(out, crc(out.data() + ihdr, 17));
    append_idat(out, zlib);
    put32(out, 0);
    const std::size_t iend = out.size();
    out.insert(out.end(), {'I', 'E', 'N', 'D'});
    put32(out, crc(out.data() + iend, 4));
    return out;
}

}  // namespace

std::expected<std::vector<std::uint8_t>, std::string> encode(const Image& img,
                                                             const Params& params) {
    if (img.width <= 0 || img.height <= 0 ||
        img.rgba.size() != static_cast<std::size_t>(img.width) * img.height * 4)
        return std::unexpected(std::string("png: image is empty or its size is inconsistent"));
    const int max_level = params.deflater == Deflater::libdeflate ? 12 : 9;
    if (params.level < 0 || params.level > max_level)
        return std::unexpected(fmt::format("png: {} level {} is outside [0, {}]",
                                           to_string(params.deflater), params.level, max_level));
    const int strips = std::clamp(params.strips, 1, img.height);
    if (strips > 1 && params.deflater != Deflater::zlib)
        return std::unexpected(std::string("png: parallel strips need zlib"));

    const bool rgb = params.rgb_when_opaque && all_opaque(img);
    const std::size_t stride = static_cast<std::size_t>(img.width) * (rgb ? 3 : 4) + 1;
    Scratch& s = scratch();
    const std::size_t filtered_size = stride * static_cast<std::size_t>(img.height);
    if (s.filtered.size() < filtered_size)
        s.filtered.resize(filtered_size);

    if (strips == 1) {
        filter_rows(img, rgb, params.filter, 0, img.height, s.filtered.data());
        const std::span<const std::uint8_t> in(s.filtered.data(), filtered_size);
        std::size_t size = 0;
        if (params.deflater == Deflater::libdeflate) {
            auto*& c = s.compressors[static_cast<std::size_t>(params.level)];
            if (!c)
                c = libdeflate_alloc_compressor(params.level);
            if (!c)
                return std::unexpected(std::string("png: libdeflate_alloc_compressor failed"));
            const std::size_t cap = libdeflate_zlib_compress_bound(c, in.size());
            if (s.compressed.size() < cap)
                s.compressed.resize(cap);
            size = libdeflate_zlib_compress(c, in.data(), in.size(), s.compressed.data(), cap);
            if (size == 0)
                return std::unexpected(std::string("png: libdeflate_zlib_compress failed"));
        } else {
            auto r = zlib_compress(in, s.compressed, params.level, params.strategy, false, true);
            if (!r)
                return std::unexpected(r.error());
            size = *r;
        }
        const std::span<const std::uint8_t> piece(s.compressed.data(), size);
        return assemble(img, rgb, std::span(&piece, 1));
    }

    // Parallel strips: each is filtered (from the raw rows, so the first row of a strip still
    // predicts from the last row of the one above) and deflated as a raw stream of its own,
    // ended by a full flush (byte-aligned, not final) except the last; the zlib stream is the
    // 2-byte header, the strips, and the Adler-32 of all the filtered bytes.
    if (s.strips.size() < static_cast<std::size_t>(strips))
        s.strips.resize(static_cast<std::size_t>(strips));
    struct Result {
        std::size_t size = 0;
        std::uint32_t adler = 1;
        std::size_t length = 0;
        std::string error;
    };
    std::vector<Result> results(static_cast<std::size_t>(strips));
    auto run_strip = [&](int k) {
        const int y0 = static_cast<int>(static_cast<long long>(img.height) * k / strips);
        const int y1 = static_cast<int>(static_cast<long long>(img.height) * (k + 1) / strips);
        std::uint8_t* f = s.filtered.data() + stride * static_cast<std::size_t>(y0);
        filter_rows(img, rgb, params.filter, y0, y1, f);
        const std::span<const std::uint8_t> in(f, stride * static_cast<std::size_t>(y1 - y0));
        Result& r = results[static_cast<std::size_t>(k)];
        r.adler = adler(in);
        r.length = in.size();
        auto z = zlib_compress(in, s.strips[static_cast<std::size_t>(k)], params.level,
                               params.strategy, true, k == strips - 1);
        if (z)
            r.size = *z;
        else
            r.error = z.error();
    };
    {
        std::vector<std::jthread> workers;
        int inline_from = strips;
        for (int k = 1; k < strips; ++k) {
            try {
                workers.emplace_back(run_strip, k);
            } catch (const std::system_error&) {
                inline_from = k;  // no more threads: the rest on this one
                break;
            }
        }
        run_strip(0);
        for (int k = inline_from; k < strips; ++k)
            run_strip(k);
    }  // joined
    std::uint32_t combined = 1;
    for (const Result& r : results) {
        if (!r.error.empty())
            return std::unexpected(r.error);
        combined = static_cast<std::uint32_t>(
            adler32_combine(combined, r.adler, static_cast<z_off_t>(r.length)));
    }
    const int flevel = params.level <= 1 ? 0 : params.level <= 5 ? 1 : params.level == 6 ? 2 : 3;
    unsigned header = (0x78u << 8) | (static_cast<unsigned>(flevel) << 6);
    header += 31 - header % 31;
    const std::array<std::uint8_t, 2> zhead{static_cast<std::uint8_t>(header >> 8),
                                            static_cast<std::uint8_t>(header)};
    const std::array<std::uint8_t, 4> ztail{
        static_cast<std::uint8_t>(combined >> 24), static_cast<std::uint8_t>(combined >> 16),
        static_cast<std::uint8_t>(combined >> 8), static_cast<std::uint8_t>(combined)};
    std::vector<std::span<const std::uint8_t>> pieces;
    pieces.emplace_back(zhead);
    for (int k = 0; k < strips; ++k)
        pieces.emplace_back(s.strips[static_cast<std::size_t>(k)].data(),
                            results[static_cast<std::size_t>(k)].size);
    pieces.emplace_back(ztail);
    return assemble(img, rgb, pieces);
}

}  // namespace tc::png
