// The file readers refuse bad input with a clear error and never run code.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "engine/error.h"
#include "engine/io/config.h"
#include "engine/io/npy.h"
#include "engine/io/tensor_file.h"
#include "engine/util/sha256.h"
#include "tests/testing.h"

using namespace diffcalib;
namespace fs = std::filesystem;

namespace {

const std::string kGolden = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/golden/";

class IoTest : public diffcalib::testing::TempDirTest {
 protected:
  std::string write(const std::string& name, const std::string& bytes) {
    std::string p = (dir_ / name).string();
    std::ofstream(p, std::ios::binary).write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    return p;
  }
  static std::string safetensors(const std::string& header, const std::string& data) {
    std::string out(8, '\0');
    uint64_t n = header.size();
    for (int i = 0; i < 8; ++i) out[i] = static_cast<char>((n >> (8 * i)) & 0xff);
    return out + header + data;
  }
  template <typename F>
  static void expect_error(F&& f, const std::string& fragment) {
    try {
      f();
      ADD_FAILURE() << "expected an error containing '" << fragment << "'";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(fragment), std::string::npos) << e.what();
    }
  }
};

std::string read_all(const std::string& p) {
  std::ifstream f(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(f), {}};
}

}  // namespace

TEST_F(IoTest, SafetensorsReadsF32F16AndBf16) {
  std::string data;
  auto put16 = [&](uint16_t v) { data += static_cast<char>(v & 0xff), data += static_cast<char>(v >> 8); };
  float f[2] = {1.5f, -2.0f};
  data.append(reinterpret_cast<const char*>(f), 8);
  put16(0x3c00), put16(0xc000);  // f16 1, -2
  put16(0x3f80), put16(0x4040);  // bf16 1, 3
  std::string h = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F16","shape":[2],"data_offsets":[8,12]},)"
                  R"("c":{"dtype":"BF16","shape":[1,2],"data_offsets":[12,16]},"__metadata__":{"format":"pt"}})";
  auto t = io::open_safetensors(write("ok.safetensors", safetensors(h, data)));
  EXPECT_EQ(t->load("a"), (std::vector<float>{1.5f, -2.0f}));
  EXPECT_EQ(t->load("b"), (std::vector<float>{1.0f, -2.0f}));
  EXPECT_EQ(t->load("c"), (std::vector<float>{1.0f, 3.0f}));
  EXPECT_EQ(t->at("c").shape, (Shape{1, 2}));
}

TEST_F(IoTest, SafetensorsRefusesMalformedFiles) {
  const std::string good = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  expect_error([&] { io::open_safetensors(write("short", "abc")); }, "too short");
  expect_error([&] { io::open_safetensors((dir_ / "missing.safetensors").string()); }, "cannot open");
  std::string header_beyond(8, '\0');
  header_beyond[0] = '\x7f', header_beyond[1] = '\x7f';
  expect_error([&] { io::open_safetensors(write("beyond", header_beyond + "{}")); }, "runs past the end");
  expect_error([&] { io::open_safetensors(write("json", safetensors("{not json", ""))); }, "not valid JSON");
  expect_error([&] { io::open_safetensors(write("offsets", safetensors(good, "1234"))); }, "outside the data section");
  expect_error([&] { io::open_safetensors(write("dtype", safetensors(R"({"a":{"dtype":"I64","shape":[1],"data_offsets":[0,8]}})", "12345678"))); },
               "unsupported dtype 'I64'");
  expect_error([&] { io::open_safetensors(write("size", safetensors(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})", "12345678"))); },
               "8 bytes for shape [3]");
  expect_error([&] { io::open_safetensors(write("neg", safetensors(R"({"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}})", "1234"))); },
               "negative dimension");
  // the tensors must tile the data section: overlapping offsets (two tensors sharing
  // bytes), a gap between tensors, or bytes after the last are refused
  expect_error([&] { io::open_safetensors(write("overlap", safetensors(
                   R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
                   "123456789012"))); }, "overlap");
  expect_error([&] { io::open_safetensors(write("same", safetensors(
                   R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})",
                   "12345678"))); }, "overlap");
  expect_error([&] { io::open_safetensors(write("gap", safetensors(
                   R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[8,12]}})",
                   "123456789012"))); }, "4 bytes before tensor 'b' belong to no tensor");
  expect_error([&] { io::open_safetensors(write("tail", safetensors(good, "1234567890"))); },
               "2 bytes at the end of the data section belong to no tensor");
  // every truncation of a real checkpoint is refused cleanly
  std::string real = read_all(kGolden + "unet/diffusion_pytorch_model.safetensors");
  for (size_t cut : {size_t(7), size_t(100), real.size() / 2, real.size() - 1})
    EXPECT_THROW(io::open_safetensors(write("cut", real.substr(0, cut))), Error) << "cut at " << cut;
}

TEST_F(IoTest, PickleThatCallsOsSystemIsRefusedAndNotRun) {
  fs::remove("/tmp/diffcalib-pickle-was-executed");
  expect_error([&] { io::open_torch(kGolden + "refuse/os_system.pt"); }, "refusing to load 'posix.system'");
  EXPECT_FALSE(fs::exists("/tmp/diffcalib-pickle-was-executed"));
}

TEST_F(IoTest, TorchReaderRefusesTruncatedAndForeignFiles) {
  std::string real = read_all(kGolden + "vae/diffusion_pytorch_model.bin");
  for (size_t cut : {size_t(10), size_t(1000), real.size() / 2, real.size() - 30})
    EXPECT_THROW(io::open_torch(write("cut.bin", real.substr(0, cut))), Error) << "cut at " << cut;
  expect_error([&] { io::open_torch(write("text.bin", std::string(100, 'x'))); }, "not a zip archive");
}

// The official DiffCalib empty_text_embed.pt is an fp16 [1, 2, 1024] tensor pickled
// on cuda:0. tests/golden/cuda_half_embed.pt has exactly that layout (the same
// data.pkl bytes but the archive name; tools/golden/make_cuda_half_pickle.py) with
// values of our own, so the format is tested everywhere. The official file itself
// lives beside the project, not in it (not ours to commit); where a checkout has it
// (../shared/reference/), its known values are checked too.
TEST_F(IoTest, OfficialEmbeddingFormatLoads) {
  auto t = io::open_torch(kGolden + "cuda_half_embed.pt");
  ASSERT_TRUE(t->contains(""));
  EXPECT_EQ(t->at("").shape, (Shape{1, 2, 1024}));
  EXPECT_EQ(t->at("").type, io::StoredType::f16);
  EXPECT_EQ(t->load(""), io::read_npy(kGolden + "cuda_half_embed.npy").data);

  const std::string official = std::string(DIFFCALIB_SOURCE_DIR) + "/../shared/reference/empty_text_embed.pt";
  if (!fs::exists(official)) return;
  auto o = io::open_torch(official);
  ASSERT_TRUE(o->contains(""));
  EXPECT_EQ(o->at("").shape, (Shape{1, 2, 1024}));
  std::vector<float> v = o->load("");
  EXPECT_NEAR(v[0], -0.31348, 1e-4);
  EXPECT_NEAR(v[1], -0.44751, 1e-4);
  EXPECT_NEAR(v[1024], 1.40918, 1e-4);
  double n0 = 0, n1 = 0;
  for (int i = 0; i < 1024; ++i) n0 += double(v[i]) * v[i], n1 += double(v[1024 + i]) * v[1024 + i];
  EXPECT_NEAR(std::sqrt(n0), 17.257, 1e-2);
  EXPECT_NEAR(std::sqrt(n1), 33.342, 1e-2);
}

TEST_F(IoTest, NpyRoundTripsAndRefusesMalformedFiles) {
  HostTensor t({2, 3}, std::vector<float>{1, 2, 3, 4, 5, 6});
  std::string p = (dir_ / "a.npy").string();
  io::write_npy(p, t);
  HostTensor r = io::read_npy(p);
  EXPECT_EQ(r.shape, t.shape);
  EXPECT_EQ(r.data, t.data);
  HostTensor one({5}, 1.0f);
  io::write_npy(p, one);
  EXPECT_EQ(io::read_npy(p).shape, (Shape{5}));
  std::string bytes = read_all(p);
  expect_error([&] { io::read_npy(write("bad.npy", "hello")); }, "not a .npy file");
  expect_error([&] { io::read_npy(write("cut.npy", bytes.substr(0, bytes.size() - 4))); }, "shorter than shape");
  std::string i64 = bytes;
  i64.replace(i64.find("<f4"), 3, "<i8");
  expect_error([&] { io::read_npy(write("i64.npy", i64)); }, "unsupported dtype");
  std::string fortran = bytes;
  fortran.replace(fortran.find("False"), 5, "True ");
  expect_error([&] { io::read_npy(write("f.npy", fortran)); }, "Fortran");
}

TEST_F(IoTest, ConfigErrorsNameTheFileAndKey) {
  expect_error([&] { io::read_json(write("c.json", "{\"a\": ")); }, "not valid JSON");
  io::Config c(nlohmann::json::parse(R"({"a": "x", "b": [1, 2]})"), "cfg.json");
  expect_error([&] { c.integer("a"); }, "cfg.json: 'a' must be an integer");
  expect_error([&] { c.integer("zzz"); }, "missing key 'zzz'");
  EXPECT_EQ(c.integers("b", 2), (std::vector<int64_t>{1, 2}));
  expect_error([&] { c.integers("b", 3); }, "a list of 3");
  EXPECT_EQ(c.integer("zzz", 7), 7);
}

// FIPS 180-4's examples, a message across many blocks given in uneven pieces, and a file.
TEST_F(IoTest, Sha256MatchesTheStandardsExamples) {
  auto of = [](const std::string& m) {
    util::Sha256 s;
    s.update(m.data(), m.size());
    return s.hex();
  };
  EXPECT_EQ(of(""), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  EXPECT_EQ(of("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  EXPECT_EQ(of("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  const std::string million(1000000, 'a');
  util::Sha256 pieces;
  for (size_t at = 0, step = 1; at < million.size(); at += step, step = step % 97 + 13)
    pieces.update(million.data() + at, std::min(step, million.size() - at));
  EXPECT_EQ(pieces.hex(), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  const std::string p = (dir_ / "m.txt").string();
  std::ofstream(p, std::ios::binary) << million;
  EXPECT_EQ(util::sha256_of_file(p), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  EXPECT_THROW(util::sha256_of_file((dir_ / "missing").string()), Error);
}
