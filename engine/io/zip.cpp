#include "engine/io/zip.h"

#include <zlib.h>

#include <fstream>
#include <vector>

#include "engine/error.h"

namespace diffcalib::io {

namespace {

// Little-endian fields of the mapped file, each checked against its end.
class Fields {
 public:
  explicit Fields(const MappedFile& f) : f_(f) {}
  void need(uint64_t at, uint64_t len) const {
    check(at <= f_.size() && len <= f_.size() - at, f_.path(), ": zip structure points past the end of the file");
  }
  uint32_t u16(uint64_t at) const {
    need(at, 2);
    return f_.data()[at] | (f_.data()[at + 1] << 8);
  }
  uint32_t u32(uint64_t at) const {
    need(at, 4);
    const uint8_t* b = f_.data() + at;
    return b[0] | (b[1] << 8) | (b[2] << 16) | (static_cast<uint32_t>(b[3]) << 24);
  }
  uint64_t u64(uint64_t at) const { return u32(at) | (static_cast<uint64_t>(u32(at + 4)) << 32); }

 private:
  const MappedFile& f_;
};

}  // namespace

ZipArchive::ZipArchive(const MappedFile& f) : f_(f) {
  const Fields z(f);
  const uint64_t n = f.size();
  check(n >= 22, f.path(), ": too short for a zip archive");
  int64_t eocd = -1;
  for (int64_t i = static_cast<int64_t>(n) - 22; i >= 0 && i >= static_cast<int64_t>(n) - 22 - 65535; --i)
    if (z.u32(i) == 0x06054b50) {
      eocd = i;
      break;
    }
  check(eocd >= 0, f.path(), ": not a zip archive (no end-of-central-directory record)");
  uint64_t count = z.u16(eocd + 10), cd_size = z.u32(eocd + 12), cd_off = z.u32(eocd + 16);
  if (count == 0xffff || cd_size == 0xffffffffu || cd_off == 0xffffffffu) {  // zip64
    check(eocd >= 20 && z.u32(eocd - 20) == 0x07064b50, f.path(), ": zip64 locator missing");
    const uint64_t rec = z.u64(eocd - 20 + 8);
    check(rec <= n && n - rec >= 56 && z.u32(rec) == 0x06064b50, f.path(), ": zip64 end record missing");
    count = z.u64(rec + 32), cd_size = z.u64(rec + 40), cd_off = z.u64(rec + 48);
  }
  check(cd_off <= n && cd_size <= n - cd_off, f.path(), ": central directory outside the file");
  check(count <= cd_size / 46, f.path(), ": the central directory is too short for ", count, " entries");
  uint64_t at = cd_off;
  for (uint64_t e = 0; e < count; ++e) {
    z.need(at, 46);
    check(z.u32(at) == 0x02014b50, f.path(), ": corrupt central directory");
    ZipEntry entry;
    entry.method = z.u16(at + 10);
    entry.crc32 = z.u32(at + 16);
    uint64_t csize = z.u32(at + 20), usize = z.u32(at + 24), local = z.u32(at + 42);
    const uint32_t name_len = z.u16(at + 28), extra_len = z.u16(at + 30), comment_len = z.u16(at + 32);
    z.need(at + 46, uint64_t(name_len) + extra_len + comment_len);
    std::string name(reinterpret_cast<const char*>(f.data() + at + 46), name_len);
    // zip64 extra field: the 0xffffffff fields, in order
    const uint64_t xend = at + 46 + name_len + extra_len;
    for (uint64_t x = at + 46 + name_len; x + 4 <= xend;) {
      const uint32_t id = z.u16(x), len = z.u16(x + 2);
      if (id == 1) {
        uint64_t y = x + 4;
        if (usize == 0xffffffffu && y + 8 <= x + 4 + len) usize = z.u64(y), y += 8;
        if (csize == 0xffffffffu && y + 8 <= x + 4 + len) csize = z.u64(y), y += 8;
        if (local == 0xffffffffu && y + 8 <= x + 4 + len) local = z.u64(y), y += 8;
      }
      x += 4 + len;
    }
    z.need(local, 30);
    check(z.u32(local) == 0x04034b50, f.path(), ": corrupt local header for '", name, "'");
    const uint64_t data = local + 30 + z.u16(local + 26) + z.u16(local + 28);
    check(entry.method == 0 || entry.method == 8, f.path(), ": entry '", name, "' uses compression method ",
          entry.method, " (only stored and deflated entries are read)");
    check(entry.method != 0 || csize == usize, f.path(), ": entry '", name, "' has inconsistent sizes");
    z.need(data, csize);
    entry.compressed = csize, entry.size = usize, entry.data = f.data() + data;
    entries_[name] = entry;
    at += 46 + name_len + extra_len + comment_len;
  }
}

void ZipArchive::extract(const std::string& name, const std::string& path) const {
  const auto it = entries_.find(name);
  check(it != entries_.end(), f_.path(), ": no entry '", name, "'");
  const ZipEntry& e = it->second;
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  check(static_cast<bool>(out), path, ": cannot write");
  uLong crc = crc32(0L, Z_NULL, 0);
  uint64_t written = 0;
  auto emit = [&](const uint8_t* p, uint64_t len) {
    check(len <= e.size - written, f_.path(), ": entry '", name, "' holds more than its ", e.size, " bytes");
    for (uint64_t done = 0; done < len;) {  // zlib's lengths are 32-bit
      const uInt piece = static_cast<uInt>(std::min<uint64_t>(len - done, 1u << 30));
      crc = crc32(crc, p + done, piece);
      done += piece;
    }
    out.write(reinterpret_cast<const char*>(p), static_cast<std::streamsize>(len));
    written += len;
  };
  constexpr uint64_t kPiece = 64ull << 20;  // read, written and released from memory in turn
  if (e.method == 0) {
    for (uint64_t at = 0; at < e.size; at += kPiece) {
      const uint64_t n = std::min(kPiece, e.size - at);
      emit(e.data + at, n);
      f_.release(e.data + at, n);
    }
  } else {
    z_stream s{};
    check(inflateInit2(&s, -MAX_WBITS) == Z_OK, "zlib: cannot start inflating");
    std::vector<uint8_t> piece(1 << 20);
    uint64_t consumed = 0;
    int rc = Z_OK;
    while (rc != Z_STREAM_END) {
      if (s.avail_in == 0 && consumed < e.compressed) {
        if (consumed > 0) f_.release(e.data + consumed - std::min(consumed, kPiece), std::min(consumed, kPiece));
        const uint64_t take = std::min<uint64_t>(e.compressed - consumed, kPiece);
        s.next_in = const_cast<Bytef*>(e.data + consumed);
        s.avail_in = static_cast<uInt>(take);
        consumed += take;
      }
      s.next_out = piece.data();
      s.avail_out = static_cast<uInt>(piece.size());
      rc = inflate(&s, Z_NO_FLUSH);
      const bool stuck = rc == Z_BUF_ERROR && s.avail_in == 0 && consumed == e.compressed;
      if ((rc != Z_OK && rc != Z_STREAM_END) || stuck) {
        inflateEnd(&s);
        fail(f_.path(), ": entry '", name, "' is damaged or cut short (", stuck ? "its data ends early" : "bad deflate data", ")");
      }
      try {
        emit(piece.data(), piece.size() - s.avail_out);
      } catch (...) {
        inflateEnd(&s);
        throw;
      }
    }
    inflateEnd(&s);
  }
  check(written == e.size, f_.path(), ": entry '", name, "' holds ", written, " bytes, not its ", e.size);
  check(crc == e.crc32, f_.path(), ": entry '", name, "' fails its CRC-32 check (damaged)");
  out.flush();
  check(static_cast<bool>(out), path, ": write error");
}

}  // namespace diffcalib::io
