#include "kernels/pairof.h"

#include <algorithm>

#include "kernels/gemm.h"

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
void decode(const std::array<Dense, 5>& dec, const RowMat& feat, RowMat& d0, RowMat& d1, RowMat& d2, RowMat& d3,
            std::vector<float>& f) {
  matmul(feat, dec[0], d0, Act::Softplus100);
  matmul(d0, dec[1], d1, Act::Softplus100);
  const Eigen::Index h1 = d1.cols();
  d2.resize(feat.rows(), h1 + feat.cols());
  d2.leftCols(h1) = d1 * kInvSqrt2;
  d2.rightCols(feat.cols()) = feat * kInvSqrt2;
  matmul(d2, dec[2], d3, Act::Softplus100);
  matmul(d3, dec[3], d2, Act::Softplus100);
  f.resize(size_t(feat.rows()));
  Eigen::Map<Eigen::VectorXf>(f.data(), feat.rows()) = (d2 * dec[4].Wt).col(0).array() + dec[4].b[0];
}

// Fusion of one point: per bone over pairs (masked soft-max), bone mask, over bones.
void fuse(const PairOFNet& net, const float* val, const float* sval, uint16_t inside, float* occ, float* soft, float* part) {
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

uint16_t boxTests(const PairOFFrame& fr, const float* x, float* q) {
  uint16_t in = 0;
  const Eigen::Vector3f p(x[0], x[1], x[2]);
  for (int k = 0; k < kBones; ++k) {
    const BoneFrame& b = fr.bones[size_t(k)];
    const Eigen::Vector3f l = b.R.transpose() * (p - b.J);
    q[3 * k] = l.x();
    q[3 * k + 1] = l.y();
    q[3 * k + 2] = l.z();
    const Eigen::Vector3f d = (l - b.c).cwiseAbs();
    if (d.x() < b.half.x() && d.y() < b.half.y() && d.z() < b.half.z()) in = uint16_t(in | (1u << k));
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
}

namespace {

// pairofBatch on at most kChunkPoints points: every intermediate matrix stays a few hundred rows, so the
// layer-by-layer GEMMs and element-wise passes run out of L2 instead of streaming megabytes.
void pairofChunk(const PairOFNet& net, const PairOFFrame& fr, const float* x, int N, float* occ, float* soft, float* part,
                 PairOFScratch& s, PairOFStats* stats) {
  s.in.resize(size_t(N));
  s.q.resize(size_t(N) * 48);
  s.featRow.assign(size_t(N) * kBones, -1);
  s.pairPoint.clear();
  s.pairId.clear();
  int R = 0, inBox = 0;
  for (int i = 0; i < N; ++i) {
    const uint16_t in = boxTests(fr, x + 3 * i, &s.q[size_t(i) * 48]);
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
  const Eigen::Index H = net.local.fcPos.out();
  // Items 3 + 4: fc_pos (latent part precomputed per bone) and block_0 once per (bone, point).
  s.X0.resize(R, H);
  {
    const auto Wxyz = net.local.fcPos.Wt.bottomRows(3);
    for (int i = 0; i < N; ++i)
      for (int k = 0; k < kBones; ++k) {
        const int r = s.featRow[size_t(i) * kBones + size_t(k)];
        if (r < 0) continue;
        const float* q = &s.q[size_t(i) * 48 + size_t(3 * k)];
        s.X0.row(r) = fr.latPos.row(k) + q[0] * Wxyz.row(0) + q[1] * Wxyz.row(1) + q[2] * Wxyz.row(2);
      }
  }
  resBlock(net.local.blk[0], s.X0, s.T0, s.F0);
  const Eigen::Index C = s.F0.cols();
  // Pair rows.
  s.Ha.resize(M, C);
  s.Hb.resize(M, C);
  for (int m = 0; m < M; ++m) {
    const int i = s.pairPoint[size_t(m)], c = s.pairId[size_t(m)];
    s.Ha.row(m) = s.F0.row(s.featRow[size_t(i) * kBones + size_t(net.pairs[size_t(c)][0])]);
    s.Hb.row(m) = s.F0.row(s.featRow[size_t(i) * kBones + size_t(net.pairs[size_t(c)][1])]);
  }
  // Item 5: blocks 1, 3, 4 on [h, max(h_a, h_b)]; the pooled halves of fc_0 and the shortcut once per pair.
  for (int b = 1; b < 4; ++b) {
    const ResBlock& blk = net.local.blk[size_t(b)];
    const Eigen::Index hin = s.Ha.cols();
    s.P = s.Ha.cwiseMax(s.Hb);
    s.R = s.P.cwiseMax(0.f);
    matmulRows(s.R, blk.fc0, blk.fc0.in() - hin, s.T, false, blk.fc0.b.data());
    matmulRows(s.P, blk.shortcut, blk.shortcut.in() - hin, s.S, false, nullptr);
    for (RowMat* h : {&s.Ha, &s.Hb}) {
      s.R = h->cwiseMax(0.f);
      s.U = s.T;
      matmulRows(s.R, blk.fc0, 0, s.U, true, nullptr, Act::Relu);
      s.Y = s.S;
      matmulRows(s.U, blk.fc1, 0, s.Y, true, blk.fc1.b.data());
      matmulRows(*h, blk.shortcut, 0, s.Y, true, nullptr);
      h->swap(s.Y);
    }
  }
  // Item 6: fc_c + decoder only for slots whose bone is inside its own box.
  std::vector<int32_t>& slotRow = s.slotRow;
  slotRow.clear();
  for (int m = 0; m < M; ++m) {
    const uint16_t in = s.in[size_t(s.pairPoint[size_t(m)])];
    const int c = s.pairId[size_t(m)];
    if ((in >> net.pairs[size_t(c)][0]) & 1) slotRow.push_back(2 * m);
    if ((in >> net.pairs[size_t(c)][1]) & 1) slotRow.push_back(2 * m + 1);
  }
  const int K = int(slotRow.size());
  s.Z.resize(K, s.Ha.cols());
  for (int r = 0; r < K; ++r) {
    const int m = slotRow[size_t(r)] >> 1;
    s.Z.row(r) = (slotRow[size_t(r)] & 1 ? s.Hb.row(m) : s.Ha.row(m)).cwiseMax(0.f);
  }
  dense(net.local.fcC, s.Z, s.Y);
  std::vector<float>& f = s.f;
  decode(net.dec, s.Y, s.D0, s.D1, s.D2, s.D3, f);
  s.val.assign(size_t(N) * 30, 0.f);
  s.sval.assign(size_t(N) * 30, 0.f);
  for (int r = 0; r < K; ++r) {
    const int m = slotRow[size_t(r)] >> 1, slot = slotRow[size_t(r)] & 1;
    const size_t o = size_t(s.pairPoint[size_t(m)]) * 30 + size_t(2 * s.pairId[size_t(m)] + slot);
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
    fuse(net, &s.val[size_t(i) * 30], &s.sval[size_t(i) * 30], s.in[size_t(i)], occ + i, soft + size_t(i) * kBones,
         part ? part + size_t(i) * kBones : nullptr);
  }
  if (stats) {
    stats->samples += N;
    stats->inBox += inBox;
    stats->boneFeatures += R;
    stats->pairEvals += M;
    stats->slotEvals += K;
    const double h = double(H), c = double(C);
    double macs = double(R) * (3 * h + h * c + c * c + h * c);
    // Blocks 1, 3, 4: the pooled halves of fc_0 and the shortcut once per pair, then both points.
    macs += 3.0 * (double(M) * (2 * c * c) + 2.0 * M * (3 * c * c));
    const auto& d = net.dec;
    macs += double(K) * (c * c + double(d[0].in() * d[0].out() + d[1].in() * d[1].out() + d[2].in() * d[2].out() +
                                        d[3].in() * d[3].out() + d[4].in() * d[4].out()));
    stats->macs += macs;
  }
}

}  // namespace

void pairofBatch(const PairOFNet& net, const PairOFFrame& fr, const float* x, int N, float* occ, float* soft, float* part,
                 PairOFScratch& s, PairOFStats* stats) {
  s.inside.resize(size_t(N));
  for (int b = 0; b < N; b += kChunkPoints) {
    pairofChunk(net, fr, x + 3 * size_t(b), std::min(kChunkPoints, N - b), occ + b, soft + size_t(kBones) * size_t(b),
                part ? part + size_t(kBones) * size_t(b) : nullptr, s, stats);
    std::copy(s.in.begin(), s.in.end(), s.inside.begin() + b);
  }
}

void pairofScalar(const PairOFNet& net, const PairOFFrame& fr, const float* x, float* occ, float* soft, float* part) {
  const GemmScope oracle({GemmBackend::Eigen, Precision::F32});  // the oracle never uses the dispatched GEMMs
  float q[48];
  const uint16_t in = boxTests(fr, x, q);
  float val[30] = {}, sval[30] = {};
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
