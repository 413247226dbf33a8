#include "core/import/mano_import.h"

#include <cstring>

#include "core/base/error.h"

namespace hvr {

namespace {

const std::vector<std::string> kManoGlobals = {"numpy.core.multiarray._reconstruct",
                                               "numpy.ndarray",
                                               "numpy.dtype",
                                               "chumpy.ch.Ch",
                                               "chumpy.reordering.Select",
                                               "scipy.sparse.csc.csc_matrix",
                                               "scipy.sparse._csc.csc_matrix",
                                               "_codecs.encode"};

bool isObj(const PyRef& v, const char* cls) {
  return v && v->kind == PyObj::Object && v->callable && v->callable->s == cls;
}

PyRef stateGet(const PyRef& obj, const std::string& key) {
  if (!obj->state) return nullptr;
  PyRef st = obj->state;
  if (st->kind == PyObj::Tuple && !st->items.empty()) st = st->items[0];  // (dict, slotstate)
  return st->get(key);
}

std::vector<int64_t> intTuple(const PyRef& t, const std::string& what) {
  if (!t || (t->kind != PyObj::Tuple && t->kind != PyObj::List))
    fail(what, ": expected a shape tuple");
  std::vector<int64_t> v;
  for (auto& x : t->items) {
    if (x->kind != PyObj::Int || x->i < 0)
      fail(what, ": shape entry is not a non-negative integer");
    v.push_back(x->i);
  }
  return v;
}

Tensor ndarray(const PyRef& v, const std::string& what) {
  // _reconstruct(ndarray, (0,), b'b') with BUILD state (version, shape, dtype, is_fortran, data).
  if (!v->state || v->state->kind != PyObj::Tuple || v->state->items.size() < 4)
    fail(what, ": numpy array without its state");
  const auto& st = v->state->items;
  // (version, shape, dtype, is_fortran, data); version optional
  const size_t o = st.size() >= 5 ? 1 : 0;
  std::vector<int64_t> shape = intTuple(st[o], what);
  const PyRef& dt = st[o + 1];
  if (!isObj(dt, "numpy.dtype") || !dt->args || dt->args->items.empty() ||
      dt->args->items[0]->kind != PyObj::Str)
    fail(what, ": numpy array with an unsupported dtype");
  std::string code = dt->args->items[0]->s;
  std::string endian = "<";
  if (dt->state && dt->state->kind == PyObj::Tuple && dt->state->items.size() > 1 &&
      dt->state->items[1]->kind == PyObj::Str)
    endian = dt->state->items[1]->s;
  if (endian == ">") fail(what, ": big-endian numpy arrays are not supported");
  const bool fortran = st[o + 2]->kind == PyObj::Bool
                           ? st[o + 2]->i != 0
                           : (st[o + 2]->kind == PyObj::Int && st[o + 2]->i != 0);
  const PyRef& raw = st[o + 3];
  if (raw->kind != PyObj::Str && raw->kind != PyObj::Bytes)
    fail(what, ": numpy array data is not raw bytes (object arrays are not supported)");
  Tensor t;
  struct D {
    const char* c;
    DType d;
  };
  const D table[] = {{"f8", DType::F64}, {"f4", DType::F32}, {"f2", DType::F16},
                     {"i8", DType::I64}, {"i4", DType::I32}, {"i2", DType::I16},
                     {"i1", DType::I8},  {"u1", DType::U8},  {"b1", DType::BOOL},
                     {"u4", DType::I64}, {"u8", DType::I64}};
  bool found = false;
  for (auto& d : table)
    if (code == d.c) {
      t.dtype = d.d;
      found = true;
    }
  if (!found) fail(what, ": numpy dtype '", code, "' is not supported");
  t.shape = shape;
  const int64_t n = t.numel();
  const size_t srcSize = code == "u4" ? 4 : code == "u8" ? 8 : dtypeSize(t.dtype);
  if (raw->s.size() != size_t(n) * srcSize)
    fail(what, ": numpy array of shape ", shapeStr(shape), " and dtype ", code, " needs ",
         size_t(n) * srcSize, " bytes, has ", raw->s.size());
  std::vector<uint8_t> src(raw->s.begin(), raw->s.end());
  if (code == "u4" || code == "u8") {  // widen unsigned to int64
    std::vector<uint8_t> w(size_t(n) * 8, 0);
    for (int64_t i = 0; i < n; ++i)
      std::memcpy(&w[size_t(i) * 8], &src[size_t(i) * srcSize], srcSize);
    src.swap(w);
  }
  const size_t es = dtypeSize(t.dtype);
  if (fortran && shape.size() > 1) {
    t.data.resize(src.size());
    std::vector<int64_t> idx(shape.size(), 0);
    for (int64_t e = 0; e < n; ++e) {
      int64_t fi = 0, mul = 1;
      for (size_t k = 0; k < shape.size(); ++k) {
        fi += idx[k] * mul;
        mul *= shape[k];
      }
      std::memcpy(&t.data[size_t(e) * es], &src[size_t(fi) * es], es);
      for (size_t k = shape.size(); k-- > 0;) {
        if (++idx[k] < shape[k]) break;
        idx[k] = 0;
      }
    }
  } else {
    t.data = std::move(src);
  }
  return t;
}

}  // namespace

Tensor pyToTensor(const PyRef& v, const std::string& what) {
  if (!v) fail(what, ": missing value");
  if (v->kind == PyObj::TensorK) return *v->tensor;
  if (isObj(v, "numpy.core.multiarray._reconstruct")) return ndarray(v, what);
  if (isObj(v, "chumpy.ch.Ch")) {
    PyRef x = stateGet(v, "x");
    if (!x) fail(what, ": chumpy.ch.Ch object without its 'x' array");
    return pyToTensor(x, what);
  }
  if (isObj(v, "chumpy.reordering.Select")) {
    PyRef a = stateGet(v, "a"), idxs = stateGet(v, "idxs"), ps = stateGet(v, "preferred_shape");
    if (!a || !idxs) fail(what, ": chumpy.reordering.Select without 'a' and 'idxs'");
    Tensor src = pyToTensor(a, what);
    auto idx = pyToTensor(idxs, what).toInt64();
    Tensor t;
    t.dtype = src.dtype;
    const size_t es = dtypeSize(src.dtype);
    for (int64_t i : idx) {
      if (i < 0 || i >= src.numel())
        fail(what, ": Select index ", i, " outside the ", src.numel(), "-element array");
      t.data.insert(t.data.end(), src.data.begin() + long(size_t(i) * es),
                    src.data.begin() + long(size_t(i + 1) * es));
    }
    t.shape = ps ? intTuple(ps, what) : std::vector<int64_t>{int64_t(idx.size())};
    if (t.numel() != int64_t(idx.size()))
      fail(what, ": Select preferred_shape ", shapeStr(t.shape), " does not hold ", idx.size(),
           " values");
    return t;
  }
  if (isObj(v, "scipy.sparse.csc.csc_matrix") || isObj(v, "scipy.sparse._csc.csc_matrix")) {
    PyRef shp = stateGet(v, "_shape");
    if (!shp) shp = stateGet(v, "shape");
    auto shape = intTuple(shp, what);
    if (shape.size() != 2) fail(what, ": CSC matrix shape is not 2-d");
    auto data = pyToTensor(stateGet(v, "data"), what).toFloat();
    auto indices = pyToTensor(stateGet(v, "indices"), what).toInt64();
    auto indptr = pyToTensor(stateGet(v, "indptr"), what).toInt64();
    const int64_t R = shape[0], C = shape[1];
    if (int64_t(indptr.size()) != C + 1)
      fail(what, ": CSC indptr has ", indptr.size(), " entries, expected ", C + 1);
    if (indices.size() != data.size()) fail(what, ": CSC indices and data lengths differ");
    std::vector<double> dense(size_t(R * C), 0.0);
    auto dataD = pyToTensor(stateGet(v, "data"), what);
    for (int64_t c = 0; c < C; ++c) {
      if (indptr[size_t(c)] < 0 || indptr[size_t(c)] > indptr[size_t(c + 1)] ||
          indptr[size_t(c + 1)] > int64_t(data.size()))
        fail(what, ": CSC indptr is not monotone within the data");
      for (int64_t k = indptr[size_t(c)]; k < indptr[size_t(c + 1)]; ++k) {
        const int64_t r = indices[size_t(k)];
        if (r < 0 || r >= R) fail(what, ": CSC row index ", r, " outside ", R);
        double val;
        if (dataD.dtype == DType::F64)
          std::memcpy(&val, &dataD.data[size_t(k) * 8], 8);
        else
          val = data[size_t(k)];
        dense[size_t(r * C + c)] += val;
      }
    }
    Tensor t;
    t.dtype = DType::F64;
    t.shape = shape;
    t.data.resize(dense.size() * 8);
    std::memcpy(t.data.data(), dense.data(), t.data.size());
    return t;
  }
  fail(what, ": a ", v->kindName(), v->callable ? " of " + v->callable->s : std::string(),
       " is not an array");
}

HandModel importManoPickleBytes(const std::vector<uint8_t>& bytes, const std::string& name,
                                bool left, const ManoImportOptions& opt) {
  PickleOptions po;
  po.extraGlobals = kManoGlobals;
  PyRef root = loadPickle(bytes.data(), bytes.size(), po, name);
  if (root->kind != PyObj::Dict) fail(name, ": a MANO file holds a dict, found ", root->kindName());
  auto arr = [&](const char* key, const std::vector<int64_t>& shape) {
    PyRef v = root->get(key);
    if (!v) fail(name, ": MANO key '", key, "' is missing");
    Tensor t = pyToTensor(v, name + " '" + key + "'");
    bool ok = t.shape.size() == shape.size();
    for (size_t i = 0; ok && i < shape.size(); ++i) ok = shape[i] < 0 || shape[i] == t.shape[i];
    if (!ok)
      fail(name, ": MANO key '", key, "' has shape ", shapeStr(t.shape), ", expected ",
           shapeStr(shape));
    return t;
  };
  Tensor vt = arr("v_template", {-1, 3});
  const int64_t V = vt.shape[0];
  Tensor f = arr("f", {-1, 3}), w = arr("weights", {V, 16}), kt = arr("kintree_table", {2, 16});
  Tensor jr = arr("J_regressor", {16, V}), sd = arr("shapedirs", {V, 3, -1}),
         pd = arr("posedirs", {V, 3, 135});
  Tensor hc = arr("hands_components", {-1, 45}), hm = arr("hands_mean", {45});
  HandModel m;
  auto toMat = tensorToMatrix;
  m.v_template = tensorToMatrix(vt, V, 3);
  m.faces = tensorToFaces(f, V, name + ": MANO key 'f'");
  m.weights = toMat(w, V, 16);
  m.J_regressor = toMat(jr, 16, V);
  const int64_t B = sd.shape[2];
  m.shapedirs = toMat(sd, 3 * V, B);
  if (left)
    // smplx#48: x of MANO_LEFT shapedirs
    m.shapedirs(Eigen::seq(0, Eigen::last, 3), Eigen::all) *= -1.f;
  m.posedirs = toMat(pd, 3 * V, 135);
  {
    auto h = hm.toFloat();
    m.hands_mean = Eigen::Map<Eigen::VectorXf>(h.data(), 45);
  }
  MatXf comps = toMat(hc, hc.shape[0], 45);
  m.hands_components = MatXf::Zero(45, 45);
  m.hands_components.topRows(std::min<Eigen::Index>(45, comps.rows())) =
      comps.topRows(std::min<Eigen::Index>(45, comps.rows()));
  auto par = kt.toInt64();
  for (int j = 0; j < 16; ++j) m.parents[size_t(j)] = j == 0 ? -1 : int(par[size_t(j)]);
  m.tip_ids = opt.tipIds;
  m.side = left ? Side::Left : Side::Right;
  m.name = opt.name.empty() ? std::string("mano-") + sideName(m.side) : opt.name;
  m.license = opt.license;
  m.seal_loop = findBoundaryLoop(m.faces, int(V));
  try {
    m.validate();
  } catch (const Error& e) {
    fail(name, ": ", e.what());
  }
  return m;
}

HandModel importManoPickle(const std::string& path, const ManoImportOptions& opt) {
  auto bytes = readFileBytes(path, size_t(1) << 30);
  bool left = opt.forceSide == 1 || (opt.forceSide < 0 && (path.find("LEFT") != std::string::npos ||
                                                           path.find("left") != std::string::npos));
  return importManoPickleBytes(bytes, path, left, opt);
}

}  // namespace hvr
