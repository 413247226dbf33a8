// The batched PairOF occupancy (handavatar-reference.md 3): part and local encoders, the pair
// decoder and its bf16 folds, the bone masks and the soft maximum, on the dispatched GEMMs. Why one
// file of ~530 lines: one chunked evaluation whose scratch buffers and folded weights are internal
// to it.
#include "kernels/pairof.h"

#include <algorithm>
#include <mutex>

#include "kernels/gemm.h"
#include "kernels/gemm_avx512.h"

namespace hvr::kern {

namespace {

constexpr float kInvSqrt2 = 0.70710678118654752f;

// y = fc1(relu(fc0(relu(x)))) + shortcut(x)
void resBlock(const ResBlock& b, const RowMat& x, RowMat& t, RowMat& y) {
  thread_local RowMat rx;
  rx = x.cwiseMax(0.f);
  matmul(rx, b.fc0, t, Act::Relu);
  matmul(t, b.fc1, y);
  matmulRows(x, b.shortcut, 0, y, true, nullptr);
}

// The decoder on rows of 64-d features -> raw f per row.
void decode(const std::array<Dense, 5>& dec, const RowMat& feat, RowMat& d0, RowMat& d1, RowMat& d2,
            RowMat& d3, std::vector<float>& f) {
  matmul(feat, dec[0], d0, Act::Softplus100);
  matmul(d0, dec[1], d1, Act::Softplus100);
  const Eigen::Index h1 = d1.cols();
  d2.resize(feat.rows(), h1 + feat.cols());
  d2.leftCols(h1) = d1 * kInvSqrt2;
  d2.rightCols(feat.cols()) = feat * kInvSqrt2;
  matmul(d2, dec[2], d3, Act::Softplus100);
  matmul(d3, dec[3], d2, Act::Softplus100);
  f.resize(size_t(feat.rows()));
  Eigen::Map<Eigen::VectorXf>(f.data(), feat.rows()) =
      (d2 * dec[4].Wt).col(0).array() + dec[4].b[0];
}

// Fusion of one point: per bone over pairs (masked soft-max), bone mask, over bones.
void fuse(const PairOFNet& net, const float* val, const float* sval, uint16_t inside, float* occ,
          float* soft, float* part) {
  float P[kBones], S[kBones];
  for (int k = 0; k < kBones; ++k) {
    float v[kPairs], sv[kPairs];
    int n = 0;
    for (int c = 0; c < kPairs; ++c)
      for (int slot = 0; slot < 2; ++slot)
        if (net.pairs[size_t(c)][size_t(slot)] == k) {
          v[n] = val[2 * c + slot];
          sv[n] = sval[2 * c + slot];
          ++n;
        }
    const bool in = (inside >> k) & 1;
    P[k] = in ? maskedSoftmax(v, n, net.sigma) : 0.f;
    S[k] = in ? maskedSoftmax(sv, n, net.sigma) : 0.f;
  }
  *occ = maskedSoftmax(P, kBones, net.sigma);
  for (int k = 0; k < kBones; ++k) soft[k] = S[k];
  if (part)
    for (int k = 0; k < kBones; ++k) part[k] = P[k];
}

// Per bone, the half size of the box a sample must lie in: the padded box, and with a bone margin m
// > 0 also the tight part box (the padded one / padding) grown by m on every side - their
// intersection, as both are centred on the same point.
std::array<Eigen::Vector3f, kBones> nearBoxes(const PairOFFrame& fr, float margin, float padding) {
  std::array<Eigen::Vector3f, kBones> near;
  for (int k = 0; k < kBones; ++k) {
    const Eigen::Vector3f& h = fr.bones[size_t(k)].half;
    near[size_t(k)] =
        margin > 0 ? Eigen::Vector3f(h.cwiseMin(h / padding + Eigen::Vector3f::Constant(margin)))
                   : h;
  }
  return near;
}

// Bit k: x inside near[k] (nearBoxes) about bone k's box centre.
uint16_t boxTests(const PairOFFrame& fr, const float* x, float* q,
                  const std::array<Eigen::Vector3f, kBones>& near) {
  uint16_t in = 0;
  const Eigen::Vector3f p(x[0], x[1], x[2]);
  for (int k = 0; k < kBones; ++k) {
    const BoneFrame& b = fr.bones[size_t(k)];
    const Eigen::Vector3f l = b.R.transpose() * (p - b.J);
    q[3 * k] = l.x();
    q[3 * k + 1] = l.y();
    q[3 * k + 2] = l.z();
    const Eigen::Vector3f d = (l - b.c).cwiseAbs();
    const Eigen::Vector3f& n = near[size_t(k)];
    if (d.x() < n.x() && d.y() < n.y() && d.z() < n.z()) in = uint16_t(in | (1u << k));
  }
  return in;
}

}  // namespace

void PairOFStats::add(const PairOFStats& o) {
  samples += o.samples;
  inBox += o.inBox;
  boneFeatures += o.boneFeatures;
  pairEvals += o.pairEvals;
  slotEvals += o.slotEvals;
  macs += o.macs;
}

RowVec encodePart(const PointNet& net, const RowMat& pts) {
  RowMat x, t, y;
  dense(net.fcPos, pts, x);
  resBlock(net.blk[0], x, t, y);
  for (int b = 1; b < 4; ++b) {
    RowMat in(y.rows(), 2 * y.cols());
    in.leftCols(y.cols()) = y;
    in.rightCols(y.cols()).rowwise() = y.colwise().maxCoeff();
    resBlock(net.blk[size_t(b)], in, t, y);
  }
  RowMat pooled = y.colwise().maxCoeff().cwiseMax(0.f);
  RowMat out;
  dense(net.fcC, pooled, out);
  return out.row(0);
}

void prepareLocalLatents(const PairOFNet& net, PairOFFrame* fr) {
  const Eigen::Index L = fr->z.cols();
  fr->latPos.noalias() = fr->z * net.local.fcPos.Wt.topRows(L);
  fr->latPos.rowwise() += net.local.fcPos.b;
  const Dense& sc = net.local.blk[0].shortcut;
  fr->latShort.noalias() = fr->latPos * sc.Wt;
  fr->xyzShort.noalias() = net.local.fcPos.Wt.bottomRows(3) * sc.Wt;
}

namespace {

// pairofBatch on at most kChunkPoints points: every intermediate matrix stays a few hundred rows,
// so the layer-by-layer GEMMs and element-wise passes run out of L2 instead of streaming megabytes.
// Buffers are plain vectors that only grow (Eigen matrices reallocate on every size change), and
// the two points of each pair are stacked (rows [0, M) the a-points, [M, 2M) the b-points) so each
// layer is one GEMM.
template <class T>
T* grow(std::vector<T>& v, size_t n) {
  if (v.size() < n) v.resize(n);
  return v.data();
}

std::mutex gFuseMutex;
// The decoder's first layers as hvr's kernel runs them (PairOFNet::decFolded0 / decFolded2), made
// once under one lock: fc_c (y = x Wc + bc) folded into the two layers that read it, lin0 o fc_c =
// x (Wc W0) + (bc W0 + b0), and the skip layer with its input scale 1/sqrt(2) in the weights, [h1,
// fc_c(x)] W2s = h1 W2s_top + x (Wc W2s_bottom) + (b2 + bc W2s_bottom), W2s = W2 / sqrt(2).
struct FoldedDecoder {
  const Dense &lin0, &lin2;
};
FoldedDecoder decFolded(const PairOFNet& net) {
  std::lock_guard<std::mutex> g(gFuseMutex);
  if (!net.decFolded0) {
    const Dense &c = net.local.fcC, &l0 = net.dec[0], &l2 = net.dec[2];
    const Eigen::Index h = net.dec[1].out(), f = c.out();
    const RowMat w2s = l2.Wt * kInvSqrt2;
    auto d0 = std::make_shared<Dense>();
    d0->Wt = c.Wt * l0.Wt;
    d0->b = c.b * l0.Wt + l0.b;
    auto d2 = std::make_shared<Dense>();
    d2->Wt.resize(h + c.in(), l2.out());
    d2->Wt.topRows(h) = w2s.topRows(h);
    d2->Wt.bottomRows(c.in()) = c.Wt * w2s.bottomRows(f);
    d2->b = l2.b + c.b * w2s.bottomRows(f);
    net.decFolded2 = std::move(d2);
    net.decFolded0 = std::move(d0);
  }
  return {*net.decFolded0, *net.decFolded2};
}
// [fc1; shortcut rows [0, rows)] with fc1's bias (see ResBlock::fc1Shortcut).
const Dense& fc1Shortcut(const ResBlock& b, int rows) {
  std::lock_guard<std::mutex> g(gFuseMutex);
  if (!b.fc1Shortcut) {
    auto d = std::make_shared<Dense>();
    d->Wt.resize(b.fc1.in() + rows, b.fc1.out());
    d->Wt.topRows(b.fc1.in()) = b.fc1.Wt;
    d->Wt.bottomRows(rows) = b.shortcut.Wt.topRows(rows);
    d->b = b.fc1.b;
    b.fc1Shortcut = std::move(d);
  }
  return *b.fc1Shortcut;
}

void reluCopy(const float* x, float* y, size_t n) {
  for (size_t i = 0; i < n; ++i) y[i] = std::max(x[i], 0.f);
}

void pairofChunk(const PairOFNet& net, const PairOFFrame& fr, const float* x, int N, float* occ,
                 float* soft, float* part, PairOFScratch& s, PairOFStats* stats, float boneMargin) {
  s.in.resize(size_t(N));
  s.q.resize(size_t(N) * kBoneCoords);
  s.featRow.assign(size_t(N) * kBones, -1);
  s.pairPoint.clear();
  s.pairId.clear();
  int R = 0, inBox = 0;
  const auto near = nearBoxes(fr, boneMargin, net.bboxPadding);
  for (int i = 0; i < N; ++i) {
    const uint16_t in = boxTests(fr, x + 3 * i, &s.q[size_t(i) * kBoneCoords], near);
    s.in[size_t(i)] = in;
    if (!in) continue;  // item 1: outside every bone box, alpha = soft = 0 exactly
    ++inBox;
    uint32_t need = 0;
    for (int c = 0; c < kPairs; ++c) {
      const int a = net.pairs[size_t(c)][0], b = net.pairs[size_t(c)][1];
      if (((in >> a) | (in >> b)) & 1) {
        need |= (1u << a) | (1u << b);
        s.pairPoint.push_back(i);
        s.pairId.push_back(c);
      }
    }
    for (int k = 0; k < kBones; ++k)
      if ((need >> k) & 1) s.featRow[size_t(i) * kBones + size_t(k)] = R++;
  }
  const int M = int(s.pairPoint.size());
  const int H = net.local.fcPos.out(), C = net.local.blk[0].fc1.out();
  const bool fused = hvrKernelActive();
  // Items 3 + 4: fc_pos (latent part precomputed per bone) and block_0 once per (bone, point). On
  // hvr's kernel path block_0's shortcut, linear in fc_pos's output, comes the same way (A0, f32):
  // a per-bone row plus three rows times the point's xyz instead of a 128-deep product.
  float* X0 = grow(s.bX0, size_t(R) * H);
  float* A0 = fused ? grow(s.bA0, size_t(R) * C) : nullptr;
  {
    const auto Wxyz = net.local.fcPos.Wt.bottomRows(3);
    const auto& Sx = fr.xyzShort;
    for (int i = 0; i < N; ++i)
      for (int k = 0; k < kBones; ++k) {
        const int r = s.featRow[size_t(i) * kBones + size_t(k)];
        if (r < 0) continue;
        const float* q = &s.q[size_t(i) * kBoneCoords + size_t(3 * k)];
        Eigen::Map<RowVec>(X0 + size_t(r) * H, H) =
            fr.latPos.row(k) + q[0] * Wxyz.row(0) + q[1] * Wxyz.row(1) + q[2] * Wxyz.row(2);
        if (A0)
          Eigen::Map<RowVec>(A0 + size_t(r) * C, C) =
              fr.latShort.row(k) + q[0] * Sx.row(0) + q[1] * Sx.row(1) + q[2] * Sx.row(2);
      }
  }
  // Item 6: fc_c + decoder only for slots whose bone is inside its own box (listed here: hvr's path
  // also runs block_4's point rows only for them, as nothing pools after block_4).
  // stacked row of the slot's point; pair row m = row % M
  std::vector<int32_t>& slotRow = s.slotRow;
  slotRow.clear();
  for (int m = 0; m < M; ++m) {
    const uint16_t in = s.in[size_t(s.pairPoint[size_t(m)])];
    const int c = s.pairId[size_t(m)];
    if ((in >> net.pairs[size_t(c)][0]) & 1) slotRow.push_back(m);
    if ((in >> net.pairs[size_t(c)][1]) & 1) slotRow.push_back(M + m);
  }
  const int K = int(slotRow.size());
  const ResBlock& b0 = net.local.blk[0];
  float* Hs = nullptr;            // the last block's output rows (f32, library path)
  const uint16_t* HsB = nullptr;  // the same in bfloat16 (hvr kernel path)
  const size_t mc = size_t(M) * C;
  if (fused) {
    // hvr's kernel: rectified inputs, the pooled halves as addends and fc1 + shortcut as one
    // product are fused into the GEMMs; every activation that only feeds products is kept in
    // bfloat16 (the product would round it anyway: the same numbers, half the traffic); block 1
    // reads its pair points from F0 through a row index.
    uint16_t* T0 = grow(s.hT0, size_t(R) * C);
    uint16_t* F0 = grow(s.hF0, size_t(R) * C);
    // X0 rounded once (both of its products would round it the same way): every source below is
    // then bfloat16, which the kernel reads in place.
    uint16_t* X0b = grow(s.hX0, size_t(R) * H);
    detail::toBf16Avx512(X0, int64_t(R) * H, X0b);
    GemmEpilogue e;
    e.bias = b0.fc0.b.data();
    e.act = Act::Relu;
    e.outBf16 = T0;
    e.ldOut = C;
    const GemmSource x0r{nullptr, H, H, true, nullptr, X0b};
    gemmEx(&x0r, 1, R, b0.fc0, 0, nullptr, 0, e);
    const GemmSource t0{nullptr, C, C, false, nullptr, T0};
    e = GemmEpilogue{};
    e.bias = b0.fc1.b.data();
    e.addend = A0;
    e.ldAdd = C;
    e.addPeriod = std::max(R, 1);
    e.outBf16 = F0;
    e.ldOut = C;
    gemmEx(&t0, 1, R, b0.fc1, 0, nullptr, 0, e);
    std::vector<int32_t>& rows = s.stackRows;
    rows.resize(size_t(2 * M));
    for (int m = 0; m < M; ++m) {
      const int i = s.pairPoint[size_t(m)], c = s.pairId[size_t(m)];
      rows[size_t(m)] = s.featRow[size_t(i) * kBones + size_t(net.pairs[size_t(c)][0])];
      rows[size_t(M + m)] = s.featRow[size_t(i) * kBones + size_t(net.pairs[size_t(c)][1])];
    }
    uint16_t* P = grow(s.hP, mc);
    float* T = grow(s.bT2, mc);
    float* S = grow(s.bS, mc);
    uint16_t* U = grow(s.hU, 2 * mc);
    uint16_t* Y = grow(s.hY, 2 * mc);
    uint16_t* Yn = grow(s.hYn, 2 * mc);
    std::vector<int32_t>& slotPair = s.slotPair;
    slotPair.resize(size_t(K));
    for (int r = 0; r < K; ++r) slotPair[size_t(r)] = slotRow[size_t(r)] % M;
    for (int b = 1; b < 4; ++b) {
      const ResBlock& blk = net.local.blk[size_t(b)];
      const bool last = b == 3;  // block_4: only the slots' rows go on (to fc_c and the decoder)
      // This block's input rows: the pair points in F0 (block 1) or the previous block's output.
      const GemmSource h{nullptr, C, C, false, b == 1 ? rows.data() : nullptr, b == 1 ? F0 : Y};
      GemmSource ho = h;  // the rows this block outputs
      if (last) ho.rows = slotRow.data();
      const int64_t rowsOut = last ? K : 2 * M;
      detail::maxPairsBf16Avx512(h.Xb, h.rows, M, C, P);
      const GemmSource pr{nullptr, C, C, true, nullptr, P}, pp{nullptr, C, C, false, nullptr, P};
      e = GemmEpilogue{};
      e.bias = blk.fc0.b.data();
      gemmEx(&pr, 1, M, blk.fc0, blk.fc0.in() - C, T, C, e);
      gemmEx(&pp, 1, M, blk.shortcut, blk.shortcut.in() - C, S, C, GemmEpilogue{});
      GemmSource hr = ho;
      hr.relu = true;
      e = GemmEpilogue{};
      e.addend = T;
      e.ldAdd = C;
      e.addPeriod = M;
      e.addRows = last ? slotPair.data() : nullptr;
      e.act = Act::Relu;
      e.outBf16 = U;
      e.ldOut = C;
      gemmEx(&hr, 1, rowsOut, blk.fc0, 0, nullptr, 0, e);
      const GemmSource cat[2] = {{nullptr, C, C, false, nullptr, U}, ho};
      e = GemmEpilogue{};
      e.bias = blk.fc1.b.data();
      e.addend = S;
      e.ldAdd = C;
      e.addPeriod = M;
      e.addRows = last ? slotPair.data() : nullptr;
      e.outBf16 = Yn;
      e.ldOut = C;
      gemmEx(cat, 2, rowsOut, fc1Shortcut(blk, C), 0, nullptr, 0, e);
      std::swap(Y, Yn);
    }
    HsB = Y;  // one row per slot, in slot order
  } else {
    float* RX = grow(s.bR, size_t(std::max(R * H, 2 * M * C)));
    float* T0 = grow(s.bT, size_t(std::max(R, 2 * M)) * C);
    float* F0 = grow(s.bF0, size_t(R) * C);
    reluCopy(X0, RX, size_t(R) * H);
    gemm(RX, R, H, H, b0.fc0, 0, T0, C, false, b0.fc0.b.data(), Act::Relu);
    gemm(T0, R, C, C, b0.fc1, 0, F0, C, false, b0.fc1.b.data());
    gemm(X0, R, H, H, b0.shortcut, 0, F0, C, true, nullptr);
    // Pair rows, both points stacked.
    Hs = grow(s.bH, size_t(2 * M) * C);
    for (int m = 0; m < M; ++m) {
      const int i = s.pairPoint[size_t(m)], c = s.pairId[size_t(m)];
      const float* fa =
          F0 + size_t(s.featRow[size_t(i) * kBones + size_t(net.pairs[size_t(c)][0])]) * C;
      const float* fb =
          F0 + size_t(s.featRow[size_t(i) * kBones + size_t(net.pairs[size_t(c)][1])]) * C;
      std::copy(fa, fa + C, Hs + size_t(m) * C);
      std::copy(fb, fb + C, Hs + size_t(M + m) * C);
    }
    // Item 5: blocks 1, 3, 4 on [h, max(h_a, h_b)]; the pooled halves of fc_0 and the shortcut once
    // per pair.
    float* P = grow(s.bP, size_t(M) * C);
    float* T = grow(s.bT2, size_t(M) * C);
    float* S = grow(s.bS, size_t(M) * C);
    float* U = grow(s.bU, size_t(2 * M) * C);
    float* Y = grow(s.bY, size_t(2 * M) * C);
    for (int b = 1; b < 4; ++b) {
      const ResBlock& blk = net.local.blk[size_t(b)];
      for (size_t e = 0; e < mc; ++e) P[e] = std::max(Hs[e], Hs[mc + e]);
      reluCopy(P, RX, mc);
      gemm(RX, M, C, C, blk.fc0, blk.fc0.in() - C, T, C, false, blk.fc0.b.data());
      gemm(P, M, C, C, blk.shortcut, blk.shortcut.in() - C, S, C, false, nullptr);
      std::copy(T, T + mc, U);
      std::copy(T, T + mc, U + mc);
      reluCopy(Hs, RX, 2 * mc);
      gemm(RX, 2 * M, C, C, blk.fc0, 0, U, C, true, nullptr, Act::Relu);
      std::copy(S, S + mc, Y);
      std::copy(S, S + mc, Y + mc);
      gemm(U, 2 * M, C, C, blk.fc1, 0, Y, C, true, blk.fc1.b.data());
      gemm(Hs, 2 * M, C, C, blk.shortcut, 0, Y, C, true, nullptr);
      std::swap(s.bH, s.bY);
      std::swap(Hs, Y);
    }
  }
  const auto& d = net.dec;
  const int D0 = d[0].out(), D1 = d[1].out(), D2 = d[2].out(), D3 = d[3].out(),
            Cc = net.local.fcC.out();
  // feat (K x Cc) is written straight into the right half of the skip layer's input.
  const int W2in = D1 + Cc;
  float* Dcat = grow(s.bD2, size_t(K) * W2in);
  float* Da = grow(s.bD0, size_t(K) * std::max(D0, D3));
  float* Db = grow(s.bD1, size_t(K) * std::max(D1, D2));
  if (fused) {
    // bfloat16 between the decoder's layers too; the skip input's 1/sqrt(2) is folded into lin2's
    // weights.
    uint16_t* E0 = grow(s.hE0, size_t(K) * D0);
    uint16_t* E1 = grow(s.hE1, size_t(K) * D1);
    uint16_t* E2 = grow(s.hE2, size_t(K) * D2);
    auto toBf = [](GemmEpilogue e, uint16_t* out, int ld) {
      e.outBf16 = out;
      e.ldOut = ld;
      return e;
    };
    // fc_c is folded into lin0 and the skip half of lin2 (decFolded): both read block_4's
    // rectified rows directly.
    GemmEpilogue e;
    e.act = Act::Softplus100;
    const FoldedDecoder fd = decFolded(net);
    const Dense &f0 = fd.lin0, &f2 = fd.lin2;
    e.bias = f0.b.data();
    const GemmSource z{nullptr, C, C, true, nullptr, HsB};
    gemmEx(&z, 1, K, f0, 0, nullptr, 0, toBf(e, E0, D0));
    e.bias = d[1].b.data();
    const GemmSource e0{nullptr, D0, D0, false, nullptr, E0};
    gemmEx(&e0, 1, K, d[1], 0, nullptr, 0, toBf(e, E1, D1));
    e.bias = f2.b.data();
    const GemmSource skip[2] = {{nullptr, D1, D1, false, nullptr, E1}, z};
    gemmEx(skip, 2, K, f2, 0, nullptr, 0, toBf(e, E2, D2));
    e.bias = d[3].b.data();
    const GemmSource e2{nullptr, D2, D2, false, nullptr, E2};
    gemmEx(&e2, 1, K, d[3], 0, Da, D3, e);
  } else {
    float* Z = grow(s.bZ, size_t(K) * C);
    for (int r = 0; r < K; ++r)
      reluCopy(Hs + size_t(slotRow[size_t(r)]) * C, Z + size_t(r) * C, size_t(C));
    gemm(Z, K, C, C, net.local.fcC, 0, Dcat + D1, W2in, false, net.local.fcC.b.data());
    gemm(Dcat + D1, K, Cc, W2in, d[0], 0, Da, D0, false, d[0].b.data(), Act::Softplus100);
    gemm(Da, K, D0, D0, d[1], 0, Dcat, W2in, false, d[1].b.data(), Act::Softplus100);
    for (size_t e = 0; e < size_t(K) * W2in; ++e) Dcat[e] *= kInvSqrt2;
    gemm(Dcat, K, W2in, W2in, d[2], 0, Db, D2, false, d[2].b.data(), Act::Softplus100);
    gemm(Db, K, D2, D2, d[3], 0, Da, D3, false, d[3].b.data(), Act::Softplus100);
  }
  std::vector<float>& f = s.f;
  f.resize(size_t(K));
  Eigen::Map<Eigen::VectorXf>(f.data(), K) =
      (Eigen::Map<const RowMat>(Da, K, D3) * d[4].Wt).col(0).array() + d[4].b[0];
  s.val.assign(size_t(N) * kSlots, 0.f);
  s.sval.assign(size_t(N) * kSlots, 0.f);
  for (int r = 0; r < K; ++r) {
    const int row = slotRow[size_t(r)], m = row % M, slot = row >= M ? 1 : 0;
    const size_t o =
        size_t(s.pairPoint[size_t(m)]) * kSlots + size_t(2 * s.pairId[size_t(m)] + slot);
    s.val[o] = sigmoid(-f[size_t(r)]);
    s.sval[o] = sigmoid(-net.softBeta * f[size_t(r)]);
  }
  for (int i = 0; i < N; ++i) {
    if (!s.in[size_t(i)]) {
      occ[i] = 0.f;
      std::fill(soft + size_t(i) * kBones, soft + size_t(i + 1) * kBones, 0.f);
      if (part) std::fill(part + size_t(i) * kBones, part + size_t(i + 1) * kBones, 0.f);
      continue;
    }
    fuse(net, &s.val[size_t(i) * kSlots], &s.sval[size_t(i) * kSlots], s.in[size_t(i)], occ + i,
         soft + size_t(i) * kBones, part ? part + size_t(i) * kBones : nullptr);
  }
  if (stats) {
    stats->samples += N;
    stats->inBox += inBox;
    stats->boneFeatures += R;
    stats->pairEvals += M;
    stats->slotEvals += K;
    const double h = double(H), c = double(C);
    // fc_pos's xyz rows, fc_0, fc_1 and the shortcut (on the fused path: its xyz rows).
    double macs = double(R) * (3 * h + h * c + c * c + (fused ? 3 * c : h * c));
    // Blocks 1, 3, 4: the pooled halves of fc_0 and the shortcut once per pair, then both points.
    macs += 3.0 * double(M) * (2 * c * c) +
            (fused ? 2.0 * 2.0 * M + double(K) : 3.0 * 2.0 * M) * (3 * c * c);
    // fc_c (on the fused path folded into lin0 and lin2's skip half) and the decoder.
    macs += double(K) *
            ((fused ? 0.0 : c * c) +
             double(d[0].in() * d[0].out() + d[1].in() * d[1].out() + d[2].in() * d[2].out() +
                    d[3].in() * d[3].out() + d[4].in() * d[4].out()));
    stats->macs += macs;
  }
}

}  // namespace

void pairofBatch(const PairOFNet& net, const PairOFFrame& fr, const float* x, int N, float* occ,
                 float* soft, float* part, PairOFScratch& s, PairOFStats* stats, float boneMargin) {
  s.inside.resize(size_t(N));
  // hvr's kernel path: chunks of 32 points (measured 24-32 best on the demo frame; 96 left L2 with
  // the fused layout's extra buffers). Its results do not depend on the chunking.
  const int chunk = hvrKernelActive() ? 32 : kChunkPoints;
  for (int b = 0; b < N; b += chunk) {
    pairofChunk(net, fr, x + 3 * size_t(b), std::min(chunk, N - b), occ + b,
                soft + size_t(kBones) * size_t(b),
                part ? part + size_t(kBones) * size_t(b) : nullptr, s, stats, boneMargin);
    std::copy(s.in.begin(), s.in.end(), s.inside.begin() + b);
  }
}

void pairofScalar(const PairOFNet& net, const PairOFFrame& fr, const float* x, float* occ,
                  float* soft, float* part, float boneMargin) {
  const GemmScope oracle(
      {GemmBackend::Eigen, Precision::F32});  // the oracle never uses the dispatched GEMMs
  float q[kBoneCoords];
  const uint16_t in = boxTests(fr, x, q, nearBoxes(fr, boneMargin, net.bboxPadding));
  float val[kSlots] = {}, sval[kSlots] = {};
  if (!in) {
    *occ = 0;
    std::fill(soft, soft + kBones, 0.f);
    if (part) std::fill(part, part + kBones, 0.f);
    return;
  }
  const Eigen::Index L = fr.z.cols();
  for (int c = 0; c < kPairs; ++c) {
    const int a = net.pairs[size_t(c)][0], b = net.pairs[size_t(c)][1];
    if (!(((in >> a) | (in >> b)) & 1)) continue;
    RowMat u(2, L + 3);
    u.row(0).head(L) = fr.z.row(a);
    u.row(1).head(L) = fr.z.row(b);
    for (int j = 0; j < 3; ++j) {
      u(0, L + j) = q[3 * a + j];
      u(1, L + j) = q[3 * b + j];
    }
    RowMat h, t, y;
    dense(net.local.fcPos, u, h);
    resBlock(net.local.blk[0], h, t, y);
    for (int bb = 1; bb < 4; ++bb) {
      RowMat cat(2, 2 * y.cols());
      cat.leftCols(y.cols()) = y;
      cat.rightCols(y.cols()).rowwise() = y.colwise().maxCoeff();
      resBlock(net.local.blk[size_t(bb)], cat, t, y);
    }
    RowMat feat;
    dense(net.local.fcC, RowMat(y.cwiseMax(0.f)), feat);
    RowMat d0, d1, d2, d3;
    std::vector<float> f;
    decode(net.dec, feat, d0, d1, d2, d3, f);
    for (int slot = 0; slot < 2; ++slot) {
      val[2 * c + slot] = sigmoid(-f[size_t(slot)]);
      sval[2 * c + slot] = sigmoid(-net.softBeta * f[size_t(slot)]);
    }
  }
  fuse(net, val, sval, in, occ, soft, part);
}

}  // namespace hvr::kern
