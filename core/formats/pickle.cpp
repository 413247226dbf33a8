// Why one file of ~650 lines: the restricted unpickler is one state machine (the opcode loop, its
// memo and stack, the allow-listed globals, the cycle check) over one internal object type.
#include "core/formats/pickle.h"

#include <cstring>
#include <map>
#include <set>
#include <unordered_map>

#include "core/base/error.h"

namespace hvr {

const char* PyObj::kindName() const {
  static const char* n[] = {"None", "bool", "int", "float",  "str",     "bytes",  "tuple",
                            "list", "dict", "set", "global", "storage", "tensor", "object"};
  return n[kind];
}

PyRef PyObj::get(const std::string& key) const {
  if (kind != Dict) return nullptr;
  for (size_t i = 0; i + 1 < items.size(); i += 2)
    if (items[i]->kind == Str && items[i]->s == key) return items[i + 1];
  return nullptr;
}

namespace {

const std::map<std::string, DType> kStorageTypes = {
    {"torch.FloatStorage", DType::F32}, {"torch.DoubleStorage", DType::F64},
    {"torch.HalfStorage", DType::F16},  {"torch.BFloat16Storage", DType::BF16},
    {"torch.LongStorage", DType::I64},  {"torch.IntStorage", DType::I32},
    {"torch.ShortStorage", DType::I16}, {"torch.CharStorage", DType::I8},
    {"torch.ByteStorage", DType::U8},   {"torch.BoolStorage", DType::BOOL},
};
const std::set<std::string> kAllowed = {"torch._utils._rebuild_tensor_v2",
                                        "torch._utils._rebuild_parameter",
                                        "collections.OrderedDict",
                                        "builtins.set",
                                        "__builtin__.set",
                                        "builtins.frozenset",
                                        "torch.device",
                                        "builtins.complex"};

// Every object of the load in progress (loadPickle), so that cycles a hostile file builds (a list
// appended to itself, a dict holding itself through the memo) can be found and broken: shared_ptr
// cycles would otherwise leak on every load.
thread_local std::vector<std::weak_ptr<PyObj>>* tMade = nullptr;

PyRef make(PyObj::Kind k) {
  auto p = std::make_shared<PyObj>();
  p->kind = k;
  if (tMade) tMade->push_back(p);
  return p;
}

// Whether any object of the load refers back to itself through its children (iterative DFS).
bool hasCycle(const std::vector<std::weak_ptr<PyObj>>& made) {
  std::unordered_map<const PyObj*, int> colour;  // 1 on the path, 2 done
  for (const auto& w : made) {
    const PyRef root = w.lock();
    if (!root || colour.count(root.get())) continue;
    std::vector<std::pair<const PyObj*, size_t>> path{{root.get(), 0}};
    colour[root.get()] = 1;
    while (!path.empty()) {
      auto& [o, next] = path.back();
      const size_t nKids = o->items.size() + 3;
      if (next == nKids) {
        colour[o] = 2;
        path.pop_back();
        continue;
      }
      const size_t k = next++;
      const PyObj* c = k < o->items.size()        ? o->items[k].get()
                       : k == o->items.size()     ? o->callable.get()
                       : k == o->items.size() + 1 ? o->args.get()
                                                  : o->state.get();
      if (!c) continue;
      auto it = colour.find(c);
      if (it == colour.end()) {
        colour[c] = 1;
        path.push_back({c, 0});
      } else if (it->second == 1) {
        return true;
      }
    }
  }
  return false;
}

class Unpickler {
 public:
  Unpickler(const uint8_t* d, size_t n, const PickleOptions& o, const std::string& name)
      : d_(d), n_(n), opt_(o), name_(name) {}

  PyRef run() {
    while (true) {
      if (pos_ >= n_) fail(name_, ": pickle ends without STOP (truncated)");
      const size_t at = pos_;
      const uint8_t op = d_[pos_++];
      switch (op) {
        case 0x80: read<uint8_t>(); break;   // PROTO
        case 0x95: read<uint64_t>(); break;  // FRAME
        case '.': {                          // STOP
          if (stack_.size() != 1 || !marks_.empty())
            fail(name_, ": pickle STOP with ", stack_.size(), " values on the stack");
          return pop();
        }
        case '(': marks_.push_back(stack_.size()); break;
        case '0': pop(); break;
        case '1': popMark(); break;
        case '2': push(top()); break;
        case 'N': push(make(PyObj::None)); break;
        case 0x88:
        case 0x89: {
          auto v = make(PyObj::Bool);
          v->i = op == 0x88;
          push(v);
          break;
        }
        case 'J': pushInt(read<int32_t>()); break;
        case 'K': pushInt(read<uint8_t>()); break;
        case 'M': pushInt(read<uint16_t>()); break;
        case 0x8a:
        case 0x8b: {  // LONG1 / LONG4
          const size_t len = op == 0x8a ? read<uint8_t>() : read<uint32_t>();
          need(len);
          if (len > 8) fail(name_, ": integer of ", len, " bytes does not fit in 64 bits");
          uint64_t v = 0;
          for (size_t k = 0; k < len; ++k) v |= uint64_t(d_[pos_ + k]) << (8 * k);
          if (len > 0 && len < 8 && (d_[pos_ + len - 1] & 0x80)) v |= ~uint64_t(0) << (8 * len);
          pos_ += len;
          pushInt(int64_t(v));
          break;
        }
        case 'I':
        case 'L': {  // text INT / LONG
          std::string t = line();
          if (!t.empty() && t.back() == 'L') t.pop_back();
          if (t == "01" && op == 'I') {
            auto v = make(PyObj::Bool);
            v->i = 1;
            push(v);
            break;
          }
          if (t == "00" && op == 'I') {
            auto v = make(PyObj::Bool);
            v->i = 0;
            push(v);
            break;
          }
          try {
            pushInt(std::stoll(t));
          } catch (...) {
            fail(name_, ": bad integer literal '", t, "' at byte ", at);
          }
          break;
        }
        case 'G': {
          need(8);
          uint64_t b = 0;
          for (int k = 0; k < 8; ++k) b = b << 8 | d_[pos_ + size_t(k)];
          pos_ += 8;
          auto v = make(PyObj::Float);
          std::memcpy(&v->f, &b, 8);
          push(v);
          break;
        }
        case 'F': {
          std::string t = line();
          auto v = make(PyObj::Float);
          try {
            v->f = std::stod(t);
          } catch (...) {
            fail(name_, ": bad float literal");
          }
          push(v);
          break;
        }
        case 'X':
        case 0x8c:
        case 0x8d:
        case 'T':
        case 'U':
        case 'B':
        case 'C':
        case 0x8e: {
          const uint64_t len = op == 0x8c || op == 'U' || op == 'C' ? read<uint8_t>()
                               : op == 0x8d || op == 0x8e           ? read<uint64_t>()
                                                                    : read<uint32_t>();
          need(len);
          auto v = make(op == 'B' || op == 'C' || op == 0x8e ? PyObj::Bytes : PyObj::Str);
          v->s.assign(reinterpret_cast<const char*>(d_ + pos_), size_t(len));
          pos_ += size_t(len);
          push(v);
          break;
        }
        case 'S': {  // text STRING 'abc'
          std::string t = line();
          if (t.size() < 2) fail(name_, ": bad STRING literal");
          auto v = make(PyObj::Str);
          v->s = t.substr(1, t.size() - 2);
          push(v);
          break;
        }
        case 'V': {
          auto v = make(PyObj::Str);
          v->s = line();
          push(v);
          break;
        }
        case ')': push(container(PyObj::Tuple, {})); break;
        case 't': push(container(PyObj::Tuple, popMark())); break;
        case 0x85:
        case 0x86:
        case 0x87: {
          size_t k = size_t(op - 0x84);
          if (stack_.size() < k + base())
            fail(name_, ": TUPLE", k, " needs ", k, " values on the stack");
          std::vector<PyRef> it(stack_.end() - long(k), stack_.end());
          stack_.resize(stack_.size() - k);
          push(container(PyObj::Tuple, std::move(it)));
          break;
        }
        case ']': push(container(PyObj::List, {})); break;
        case 'l': push(container(PyObj::List, popMark())); break;
        case '}': push(container(PyObj::Dict, {})); break;
        case 'd': {
          auto it = popMark();
          if (it.size() % 2) fail(name_, ": DICT with an odd number of items");
          push(container(PyObj::Dict, std::move(it)));
          break;
        }
        case 0x8f: push(container(PyObj::Set, {})); break;
        case 0x91: push(container(PyObj::Set, popMark())); break;
        case 'a': {
          auto v = pop();
          appendTo(top(), {v}, PyObj::List);
          break;
        }
        case 'e': {
          auto it = popMark();
          appendTo(top(), std::move(it), PyObj::List);
          break;
        }
        case 0x90: {
          auto it = popMark();
          appendTo(top(), std::move(it), PyObj::Set);
          break;
        }
        case 's': {
          auto v = pop();
          auto k = pop();
          appendTo(top(), {k, v}, PyObj::Dict);
          break;
        }
        case 'u': {
          auto it = popMark();
          if (it.size() % 2) fail(name_, ": SETITEMS with an odd number of items");
          appendTo(top(), std::move(it), PyObj::Dict);
          break;
        }
        case 'c': {
          std::string mod = line(), nm = line();
          push(global(mod, nm));
          break;
        }
        case 0x93: {
          auto nm = pop(), mod = pop();
          if (nm->kind != PyObj::Str || mod->kind != PyObj::Str)
            fail(name_, ": STACK_GLOBAL needs two strings");
          push(global(mod->s, nm->s));
          break;
        }
        case 'R': {
          auto a = pop();
          auto c = pop();
          push(reduce(c, a));
          break;
        }
        case 0x81: {
          auto a = pop();
          auto c = pop();
          push(reduce(c, a));
          break;
        }            // NEWOBJ (cls, args)
        case 'b': {  // BUILD
          auto st = pop();
          auto obj = top();
          if (obj->kind == PyObj::Object || obj->kind == PyObj::Dict || obj->kind == PyObj::TensorK)
            obj->state = st;
          else
            fail(name_, ": BUILD on a ", obj->kindName(), " value");
          break;
        }
        case 'Q': {
          auto pid = pop();
          push(persistent(pid));
          break;
        }
        case 'P': fail(name_, ": text persistent id (PERSID) is not supported");
        case 'p': {
          std::string t = line();
          try {
            memoPut(size_t(std::stoull(t)));
          } catch (const Error&) {
            throw;
          } catch (...) {
            fail(name_, ": bad PUT index");
          }
          break;
        }
        case 'q': memoPut(read<uint8_t>()); break;
        case 'r': memoPut(read<uint32_t>()); break;
        case 0x94: memoPut(memo_.size()); break;
        case 'g': {
          std::string t = line();
          size_t k;
          try {
            k = size_t(std::stoull(t));
          } catch (...) {
            fail(name_, ": bad GET index");
          }
          memoGet(k);
          break;
        }
        case 'h': memoGet(read<uint8_t>()); break;
        case 'j': memoGet(read<uint32_t>()); break;
        default:
          fail(name_, ": pickle opcode 0x", hex(op), " at byte ", at,
               " is not supported by the restricted reader");
      }
    }
  }

 private:
  static std::string hex(uint8_t b) {
    const char* h = "0123456789abcdef";
    return std::string{h[b >> 4], h[b & 15]};
  }
  void need(uint64_t k) {
    if (k > n_ - pos_)
      fail(name_, ": pickle truncated at byte ", pos_, " (needs ", k, " more bytes)");
  }
  // A little-endian field of the opcode's argument (pickle's byte order, as this host's).
  template <class T>
  T read() {
    need(sizeof(T));
    T v;
    std::memcpy(&v, d_ + pos_, sizeof(T));
    pos_ += sizeof(T);
    return v;
  }
  std::string line() {
    size_t e = pos_;
    while (e < n_ && d_[e] != '\n') ++e;
    if (e >= n_) fail(name_, ": pickle truncated inside a text field");
    std::string s(reinterpret_cast<const char*>(d_ + pos_), e - pos_);
    pos_ = e + 1;
    return s;
  }
  size_t base() const { return marks_.empty() ? 0 : marks_.back(); }
  void push(PyRef v) {
    if (stack_.size() >= opt_.maxStack)
      fail(name_, ": pickle stack exceeds ", opt_.maxStack, " values");
    stack_.push_back(std::move(v));
  }
  void pushInt(int64_t x) {
    auto v = make(PyObj::Int);
    v->i = x;
    push(v);
  }
  PyRef pop() {
    if (stack_.size() <= base()) fail(name_, ": pickle stack underflow at byte ", pos_ - 1);
    PyRef v = std::move(stack_.back());
    stack_.pop_back();
    return v;
  }
  PyRef top() {
    if (stack_.size() <= base()) fail(name_, ": pickle stack underflow at byte ", pos_ - 1);
    return stack_.back();
  }
  std::vector<PyRef> popMark() {
    if (marks_.empty()) fail(name_, ": pickle uses a MARK that was never set");
    size_t m = marks_.back();
    marks_.pop_back();
    std::vector<PyRef> it(stack_.begin() + long(m), stack_.end());
    stack_.resize(m);
    return it;
  }
  PyRef container(PyObj::Kind k, std::vector<PyRef> it) {
    auto v = make(k);
    v->items = std::move(it);
    for (auto& x : v->items) v->depth = std::max(v->depth, x->depth + 1);
    if (v->depth > opt_.maxDepth)
      fail(name_, ": pickle nests deeper than ", opt_.maxDepth, " levels");
    return v;
  }
  void appendTo(const PyRef& c, std::vector<PyRef> it, PyObj::Kind k) {
    bool ok = c->kind == k || (k == PyObj::List && c->kind == PyObj::Object) ||
              (k == PyObj::Dict && c->kind == PyObj::Object);
    if (!ok) fail(name_, ": cannot add items to a ", c->kindName(), " value");
    for (auto& x : it) {
      c->depth = std::max(c->depth, x->depth + 1);
      c->items.push_back(std::move(x));
    }
    if (c->depth > opt_.maxDepth)
      fail(name_, ": pickle nests deeper than ", opt_.maxDepth, " levels");
  }
  void memoPut(size_t k) {
    if (k >= opt_.maxMemo)
      fail(name_, ": pickle memo index ", k, " exceeds the limit ", opt_.maxMemo);
    if (k >= memo_.size()) memo_.resize(k + 1);
    memo_[k] = top();
  }
  void memoGet(size_t k) {
    if (k >= memo_.size() || !memo_[k]) fail(name_, ": pickle memo index ", k, " was never stored");
    push(memo_[k]);
  }
  PyRef global(const std::string& mod, const std::string& nm) {
    std::string full = mod + "." + nm;
    bool ok = kStorageTypes.count(full) || kAllowed.count(full);
    for (auto& g : opt_.extraGlobals) ok = ok || g == full;
    if (!ok)
      fail(name_, ": pickle references global '", full,
           "', which is not on the allow-list (nothing in an asset may run code)");
    auto v = make(PyObj::Global);
    v->s = full;
    return v;
  }
  PyRef persistent(const PyRef& pid) {
    if (pid->kind != PyObj::Tuple || pid->items.size() < 5 || pid->items[0]->kind != PyObj::Str ||
        pid->items[0]->s != "storage")
      fail(name_, ": unsupported persistent id (expected ('storage', type, key, location, numel))");
    const PyRef& type = pid->items[1];
    const PyRef& key = pid->items[2];
    const PyRef& numel = pid->items[4];
    if (type->kind != PyObj::Global || !kStorageTypes.count(type->s))
      fail(name_, ": persistent id names an unknown storage type");
    if (key->kind != PyObj::Str || numel->kind != PyObj::Int || numel->i < 0)
      fail(name_, ": malformed storage persistent id");
    std::string sk = key->s;
    auto it = storages_.find(sk);
    if (it != storages_.end()) return it->second;
    auto st = make(PyObj::Storage);
    st->s = sk;
    st->dtype = kStorageTypes.at(type->s);
    st->numel = numel->i;
    if (!opt_.loadStorage)
      fail(name_, ": pickle references storage '", sk, "' but no archive is attached");
    auto bytes = opt_.loadStorage(sk, st->dtype, st->numel);
    if (bytes.size() < uint64_t(st->numel) * dtypeSize(st->dtype))
      fail(name_, ": storage '", sk, "' has ", bytes.size(), " bytes, shorter than its ", st->numel,
           " elements of ", dtypeName(st->dtype));
    st->tensor = std::make_shared<Tensor>();
    st->tensor->dtype = st->dtype;
    st->tensor->shape = {st->numel};
    st->tensor->data = std::move(bytes);
    st->tensor->data.resize(size_t(st->numel) * dtypeSize(st->dtype));
    storages_[sk] = st;
    return st;
  }
  std::vector<int64_t> ints(const PyRef& t, const char* what) {
    if (t->kind != PyObj::Tuple && t->kind != PyObj::List)
      fail(name_, ": tensor ", what, " is not a tuple");
    std::vector<int64_t> v;
    for (auto& x : t->items) {
      if (x->kind != PyObj::Int) fail(name_, ": tensor ", what, " has a non-integer entry");
      v.push_back(x->i);
    }
    return v;
  }
  PyRef reduce(const PyRef& c, const PyRef& a) {
    if (c->kind != PyObj::Global)
      fail(name_, ": REDUCE of a ", c->kindName(),
           " value (only allow-listed globals can be called)");
    if (a->kind != PyObj::Tuple) fail(name_, ": REDUCE arguments are not a tuple");
    const std::string& g = c->s;
    if (g == "collections.OrderedDict") {
      if (!a->items.empty())
        fail(name_, ": OrderedDict with constructor arguments is not supported");
      return container(PyObj::Dict, {});
    }
    if (g == "torch._utils._rebuild_parameter") {
      if (a->items.empty()) fail(name_, ": _rebuild_parameter without arguments");
      return a->items[0];
    }
    if (g == "torch._utils._rebuild_tensor_v2") {
      if (a->items.size() < 4 || a->items[0]->kind != PyObj::Storage ||
          a->items[1]->kind != PyObj::Int)
        fail(name_, ": malformed _rebuild_tensor_v2 arguments");
      const PyObj& st = *a->items[0];
      const int64_t off = a->items[1]->i;
      auto shape = ints(a->items[2], "size"), stride = ints(a->items[3], "stride");
      if (shape.size() != stride.size()) fail(name_, ": tensor size and stride lengths differ");
      int64_t numel = 1, maxIdx = off;
      for (size_t k = 0; k < shape.size(); ++k) {
        if (shape[k] < 0 || stride[k] < 0) fail(name_, ": tensor has a negative size or stride");
        if (shape[k] == 0)
          numel = 0;
        else if (numel > (int64_t(1) << 40) / shape[k])
          fail(name_, ": tensor is too large");
        else
          numel *= shape[k];
      }
      for (size_t k = 0; k < shape.size() && numel > 0; ++k) maxIdx += (shape[k] - 1) * stride[k];
      if (off < 0 || (numel > 0 && maxIdx >= st.numel))
        fail(name_, ": tensor of shape ", shapeStr(shape), " at offset ", off, " reads element ",
             maxIdx, " of storage '", st.s, "' which has ", st.numel);
      auto t = std::make_shared<Tensor>();
      t->dtype = st.dtype;
      t->shape = shape;
      const size_t es = dtypeSize(st.dtype);
      t->data.resize(size_t(numel) * es);
      std::vector<int64_t> idx(shape.size(), 0);
      const uint8_t* src = st.tensor->data.data();
      for (int64_t e = 0; e < numel; ++e) {
        int64_t s = off;
        for (size_t k = 0; k < shape.size(); ++k) s += idx[k] * stride[k];
        std::memcpy(t->data.data() + size_t(e) * es, src + size_t(s) * es, es);
        for (size_t k = shape.size(); k-- > 0;) {
          if (++idx[k] < shape[k]) break;
          idx[k] = 0;
        }
      }
      auto v = make(PyObj::TensorK);
      v->tensor = t;
      return v;
    }
    if (g == "_codecs.encode") {  // Python 3 protocol-2 bytes: encode(str, 'latin1')
      if (a->items.size() != 2 || a->items[0]->kind != PyObj::Str ||
          a->items[1]->kind != PyObj::Str ||
          (a->items[1]->s != "latin1" && a->items[1]->s != "latin-1"))
        fail(name_, ": _codecs.encode is only accepted as encode(str, 'latin1')");
      auto v = make(PyObj::Bytes);
      const std::string& u = a->items[0]->s;  // UTF-8 of code points 0..255
      for (size_t i = 0; i < u.size(); ++i) {
        const unsigned char c = static_cast<unsigned char>(u[i]);
        if (c < 0x80)
          v->s.push_back(char(c));
        else if ((c == 0xc2 || c == 0xc3) && i + 1 < u.size())
          v->s.push_back(char(((c & 0x03) << 6) | (static_cast<unsigned char>(u[++i]) & 0x3f)));
        else
          fail(name_, ": _codecs.encode argument is not a latin-1 string");
      }
      return v;
    }
    if (g == "builtins.set" || g == "__builtin__.set" || g == "builtins.frozenset") {
      auto v = container(PyObj::Set, {});
      if (!a->items.empty() &&
          (a->items[0]->kind == PyObj::List || a->items[0]->kind == PyObj::Tuple))
        v->items = a->items[0]->items;
      return v;
    }
    auto v = make(PyObj::Object);
    v->callable = c;
    v->args = a;
    v->depth = a->depth + 1;
    return v;
  }

  const uint8_t* d_;
  size_t n_, pos_ = 0;
  const PickleOptions& opt_;
  std::string name_;
  std::vector<PyRef> stack_, memo_;
  std::vector<size_t> marks_;
  std::map<std::string, PyRef> storages_;
};

}  // namespace

PyRef loadPickle(const uint8_t* data, size_t size, const PickleOptions& opt,
                 const std::string& name) {
  std::vector<std::weak_ptr<PyObj>> made;
  struct Scope {
    std::vector<std::weak_ptr<PyObj>>* prev;
    std::vector<std::weak_ptr<PyObj>>& made;
    bool broken = false;
    void breakAll() {  // no object keeps another alive: every cycle is released
      for (auto& w : made)
        if (PyRef o = w.lock()) {
          o->items.clear();
          o->callable = o->args = o->state = nullptr;
        }
      broken = true;
    }
    ~Scope() { tMade = prev; }
  } scope{tMade, made};
  tMade = &made;
  PyRef out;
  try {
    out = Unpickler(data, size, opt, name).run();
  } catch (...) {
    if (hasCycle(made)) scope.breakAll();
    throw;
  }
  if (hasCycle(made)) {
    out.reset();
    scope.breakAll();
    fail(name, ": the pickle's objects refer to themselves (a cycle); no checkpoint does that");
  }
  return out;
}

}  // namespace hvr
