// PyTorch checkpoints (.bin, .pt, .ckpt): a zip archive holding data.pkl (a
// pickle) and data/<key> (raw storages). The pickle is interpreted, never run:
// only the opcodes torch.save emits are understood, and only these globals are
// accepted: torch._utils._rebuild_tensor_v2 / _rebuild_parameter, the float
// storage types, collections.OrderedDict. Anything else (os.system, builtins.eval,
// ...) is refused before any further opcode is read. Storage locations ("cuda:0")
// are ignored: everything is read from the mapped file.
#include <cstring>
#include <functional>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <variant>

#include "engine/error.h"
#include "engine/io/tensor_file.h"
#include "engine/io/zip.h"

namespace diffcalib::io {

namespace {

// ---- pickle -------------------------------------------------------------------------------------

struct Obj;
using Ref = std::shared_ptr<Obj>;

struct StorageRef {
  StoredType type;
  std::string key;
  int64_t numel;
};

struct Obj {
  enum Kind { none, boolean, integer, real, string, tuple, list, dict, global, storage, tensor, mark } kind = none;
  int64_t i = 0;
  double f = 0;
  std::string s, s2;  // string / global module and name
  std::vector<Ref> items;
  std::vector<std::pair<Ref, Ref>> pairs;
  StorageRef st;
  StoredTensor t;
};

Ref make(Obj::Kind k) {
  auto o = std::make_shared<Obj>();
  o->kind = k;
  return o;
}

class Unpickler {
 public:
  Unpickler(const std::string& path, const ZipEntry& pkl, std::string prefix, const std::map<std::string, ZipEntry>& z)
      : path_(path), p_(pkl.data), n_(pkl.size), prefix_(std::move(prefix)), zip_(z) {}

  Ref run() {
    for (;;) {
      uint8_t op = byte();
      switch (op) {
        case 0x80: byte(); break;          // PROTO
        case 0x95: bytes(8); break;        // FRAME
        case '.': return pop();            // STOP
        case '(': push(make(Obj::mark)); break;
        case '}': push(make(Obj::dict)); break;
        case ']': push(make(Obj::list)); break;
        case ')': push(make(Obj::tuple)); break;
        case 'N': push(make(Obj::none)); break;
        case 0x88: case 0x89: { auto b = make(Obj::boolean); b->i = op == 0x88; push(b); break; }
        case 'J': { auto v = make(Obj::integer); v->i = static_cast<int32_t>(le(4)); push(v); break; }
        case 'K': { auto v = make(Obj::integer); v->i = byte(); push(v); break; }
        case 'M': { auto v = make(Obj::integer); v->i = static_cast<int64_t>(le(2)); push(v); break; }
        case 0x8a: {  // LONG1
          uint32_t len = byte();
          check(len <= 8, path_, ": pickle integer too long");
          uint64_t v = le(len);
          if (len && len < 8 && (v >> (8 * len - 1)) & 1) v |= ~0ull << (8 * len);
          auto o = make(Obj::integer);
          o->i = static_cast<int64_t>(v);
          push(o);
          break;
        }
        case 'G': {  // BINFLOAT, big-endian
          uint64_t bits = 0;
          for (int k = 0; k < 8; ++k) bits = (bits << 8) | byte();
          auto o = make(Obj::real);
          std::memcpy(&o->f, &bits, 8);
          push(o);
          break;
        }
        case 'X': str(le(4)); break;
        case 0x8c: str(byte()); break;
        case 0x8d: str(le(8)); break;
        case 'U': str(byte()); break;
        case 'T': str(le(4)); break;
        case 'C': str(byte()); break;  // SHORT_BINBYTES, treated as a string
        case 'B': str(le(4)); break;   // BINBYTES
        case 't': { auto t = make(Obj::tuple); t->items = pop_to_mark(); push(t); break; }
        case 0x85: case 0x86: case 0x87: {
          auto t = make(Obj::tuple);
          int k = op - 0x84;
          t->items.resize(k);
          for (int j = k - 1; j >= 0; --j) t->items[j] = pop();
          push(t);
          break;
        }
        case 'a': { Ref v = pop(); top(Obj::list, "APPEND")->items.push_back(v); break; }
        case 'e': { auto vs = pop_to_mark(); auto l = top(Obj::list, "APPENDS"); l->items.insert(l->items.end(), vs.begin(), vs.end()); break; }
        case 's': { Ref v = pop(), k = pop(); top(Obj::dict, "SETITEM")->pairs.emplace_back(k, v); break; }
        case 'u': {
          auto vs = pop_to_mark();
          check(vs.size() % 2 == 0, path_, ": odd SETITEMS");
          auto d = top(Obj::dict, "SETITEMS");
          for (size_t j = 0; j < vs.size(); j += 2) d->pairs.emplace_back(vs[j], vs[j + 1]);
          break;
        }
        case 'q': memo_[byte()] = peek(); break;
        case 'r': memo_[le(4)] = peek(); break;
        case 0x94: memo_[memo_.size()] = peek(); break;
        case 'h': push(memo(byte())); break;
        case 'j': push(memo(le(4))); break;
        case 'c': {
          std::string module = line(), name = line();
          push(global(module, name));
          break;
        }
        case 0x93: {  // STACK_GLOBAL
          Ref name = pop(), module = pop();
          check(name->kind == Obj::string && module->kind == Obj::string, path_, ": bad STACK_GLOBAL");
          push(global(module->s, name->s));
          break;
        }
        case 'Q': push(persistent(pop())); break;
        case 'R': { Ref args = pop(), fn = pop(); push(reduce(fn, args)); break; }
        case 0x81: { Ref args = pop(), cls = pop(); push(reduce(cls, args)); break; }  // NEWOBJ
        case 'b': pop(); break;  // BUILD: the state of OrderedDicts / tensors carries nothing we need
        default:
          fail(path_, ": unsupported pickle opcode 0x", std::hex, static_cast<int>(op), " at byte ", std::dec, pos_ - 1);
      }
    }
  }

 private:
  uint8_t byte() {
    check(pos_ < n_, path_, ": pickle ends unexpectedly");
    return p_[pos_++];
  }
  const uint8_t* bytes(uint64_t k) {
    check(k <= n_ - pos_, path_, ": pickle ends unexpectedly");
    const uint8_t* b = p_ + pos_;
    pos_ += k;
    return b;
  }
  uint64_t le(int k) {
    const uint8_t* b = bytes(static_cast<uint64_t>(k));
    uint64_t v = 0;
    for (int j = k - 1; j >= 0; --j) v = (v << 8) | b[j];
    return v;
  }
  void str(uint64_t len) {
    auto o = make(Obj::string);
    const uint8_t* b = bytes(len);
    o->s.assign(reinterpret_cast<const char*>(b), len);
    push(o);
  }
  std::string line() {
    std::string s;
    for (;;) {
      char c = static_cast<char>(byte());
      if (c == '\n') return s;
      s += c;
      check(s.size() < 256, path_, ": pickle GLOBAL name too long");
    }
  }
  void push(Ref r) {
    check(stack_.size() < (1u << 20), path_, ": pickle stack too deep");
    stack_.push_back(std::move(r));
  }
  Ref pop() {
    check(!stack_.empty(), path_, ": pickle stack underflow");
    Ref r = stack_.back();
    stack_.pop_back();
    return r;
  }
  Ref peek() {
    check(!stack_.empty(), path_, ": pickle stack underflow");
    return stack_.back();
  }
  Ref top(Obj::Kind k, const char* op) {
    Ref r = peek();
    check(r->kind == k, path_, ": pickle ", op, " on the wrong kind of object");
    return r;
  }
  std::vector<Ref> pop_to_mark() {
    std::vector<Ref> out;
    for (;;) {
      Ref r = pop();
      if (r->kind == Obj::mark) break;
      out.push_back(r);
    }
    return {out.rbegin(), out.rend()};
  }
  Ref memo(uint64_t k) {
    auto it = memo_.find(k);
    check(it != memo_.end(), path_, ": pickle refers to memo ", k, " that was never stored");
    return it->second;
  }

  Ref global(const std::string& module, const std::string& name) {
    static const std::set<std::string> allowed = {
        "torch._utils._rebuild_tensor_v2", "torch._utils._rebuild_parameter", "collections.OrderedDict",
        "torch.FloatStorage",  "torch.HalfStorage", "torch.BFloat16Storage", "torch.DoubleStorage"};
    const std::string full = module + "." + name;
    check(allowed.count(full) > 0, path_, ": refusing to load '", full,
          "' from the pickle: only tensors and OrderedDicts are allowed in a checkpoint");
    auto g = make(Obj::global);
    g->s = module;
    g->s2 = name;
    return g;
  }

  Ref persistent(const Ref& pid) {
    check(pid->kind == Obj::tuple && pid->items.size() >= 5 && pid->items[0]->kind == Obj::string &&
              pid->items[0]->s == "storage" && pid->items[1]->kind == Obj::global &&
              pid->items[2]->kind == Obj::string && pid->items[4]->kind == Obj::integer,
          path_, ": unexpected persistent id in the pickle");
    const std::string& type = pid->items[1]->s2;
    auto st = make(Obj::storage);
    st->st.type = type == "FloatStorage" ? StoredType::f32 : type == "HalfStorage" ? StoredType::f16
                : type == "BFloat16Storage" ? StoredType::bf16 : StoredType::f64;
    st->st.key = pid->items[2]->s;
    st->st.numel = pid->items[4]->i;
    return st;
  }

  Ref reduce(const Ref& fn, const Ref& args) {
    check(fn->kind == Obj::global && args->kind == Obj::tuple, path_, ": pickle calls something that is not allowed");
    const std::string full = fn->s + "." + fn->s2;
    if (full == "collections.OrderedDict") return make(Obj::dict);
    if (full == "torch._utils._rebuild_parameter") {
      check(!args->items.empty() && args->items[0]->kind == Obj::tensor, path_, ": bad _rebuild_parameter");
      return args->items[0];
    }
    if (full == "torch._utils._rebuild_tensor_v2") return rebuild_tensor(*args);
    fail(path_, ": refusing to call '", full, "' from the pickle");
  }

  std::vector<int64_t> ints(const Ref& r, const char* what) {
    check(r->kind == Obj::tuple || r->kind == Obj::list, path_, ": tensor ", what, " is not a tuple");
    std::vector<int64_t> v;
    for (auto& x : r->items) {
      check(x->kind == Obj::integer && x->i >= 0, path_, ": tensor ", what, " has a bad entry");
      v.push_back(x->i);
    }
    return v;
  }

  Ref rebuild_tensor(const Obj& args) {
    check(args.items.size() >= 4 && args.items[0]->kind == Obj::storage && args.items[1]->kind == Obj::integer,
          path_, ": bad _rebuild_tensor_v2 arguments");
    const StorageRef& st = args.items[0]->st;
    const int64_t offset = args.items[1]->i;
    auto it = zip_.find(prefix_ + "data/" + st.key);
    check(it != zip_.end(), path_, ": storage '", st.key, "' is missing from the archive");
    const uint64_t esize = stored_type_size(st.type);
    const uint64_t elements = it->second.size / esize;
    check(st.numel >= 0 && static_cast<uint64_t>(st.numel) <= elements, path_, ": storage '", st.key, "' holds ",
          elements, " elements, the pickle says ", st.numel);
    check(offset >= 0 && offset <= st.numel, path_, ": storage offset ", offset, " beyond storage '", st.key, "'");
    auto t = make(Obj::tensor);
    t->t.type = st.type;
    t->t.shape = ints(args.items[2], "size");
    t->t.stride = ints(args.items[3], "stride");
    check(t->t.shape.size() == t->t.stride.size(), path_, ": tensor size and stride differ in rank");
    t->t.data = it->second.data + offset * esize;
    t->t.span_elements = static_cast<uint64_t>(st.numel - offset);
    // contiguous strides need no gather
    int64_t expect = 1;
    bool contiguous = true;
    for (size_t d = t->t.shape.size(); d-- > 0;) {
      if (t->t.shape[d] != 1 && t->t.stride[d] != expect) contiguous = false;
      expect *= t->t.shape[d];
    }
    if (contiguous) t->t.stride.clear();
    return t;
  }

  std::string path_;
  const uint8_t* p_;
  uint64_t n_, pos_ = 0;
  std::string prefix_;
  const std::map<std::string, ZipEntry>& zip_;
  std::vector<Ref> stack_;
  std::map<uint64_t, Ref> memo_;
};

class TorchFile : public TensorFile {
 public:
  explicit TorchFile(const std::string& path) {
    file_ = std::make_unique<MappedFile>(path);
    ZipArchive zip(*file_);
    for (const auto& [name, e] : zip.entries())
      check(e.method == 0, path, ": entry '", name, "' is compressed (method ", e.method,
            "); PyTorch writes stored entries");
    const ZipEntry* pkl = nullptr;
    std::string prefix;
    for (auto& [name, e] : zip.entries()) {
      const std::string tail = "data.pkl";
      if (name.size() >= tail.size() && name.compare(name.size() - tail.size(), tail.size(), tail) == 0 &&
          (name.size() == tail.size() || name[name.size() - tail.size() - 1] == '/')) {
        pkl = &e;
        prefix = name.substr(0, name.size() - tail.size());
        break;
      }
    }
    check(pkl != nullptr, path, ": no data.pkl in the archive (not a PyTorch checkpoint)");
    Unpickler u(path, *pkl, prefix, zip.entries());
    collect(u.run(), "", 0);
    check(!tensors_.empty(), path, ": the checkpoint holds no tensors");
  }

 private:
  // A state dict (possibly nested, as in .ckpt files) or a single tensor (key "").
  void collect(const Ref& r, const std::string& prefix, int depth) {
    check(depth < 8, path(), ": checkpoint nests too deeply");
    if (r->kind == Obj::tensor) {
      tensors_[prefix] = r->t;
      return;
    }
    if (r->kind != Obj::dict) return;
    for (auto& [k, v] : r->pairs) {
      if (k->kind != Obj::string) continue;
      collect(v, prefix.empty() ? k->s : prefix + "." + k->s, depth + 1);
    }
  }
};

}  // namespace

std::unique_ptr<TensorFile> open_torch(const std::string& path) { return std::make_unique<TorchFile>(path); }

}  // namespace diffcalib::io
