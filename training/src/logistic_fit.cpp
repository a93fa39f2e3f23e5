// logistic_fit.cpp: see logistic_fit.hpp.
#include "anomnovic/training/logistic_fit.hpp"

#include <Eigen/Dense>
#include <cmath>

namespace anomnovic::training {

LogisticFit fit_logistic(const std::vector<float>& x, int k, const std::vector<double>& y,
                         double l2, int max_iterations) {
  LogisticFit fit;
  fit.weight.assign(static_cast<std::size_t>(k), 0.0);
  const Eigen::Index n = static_cast<Eigen::Index>(y.size());
  if (n == 0 || k < 0) return fit;
  // Standardised design matrix with an intercept column (index 0).
  Eigen::VectorXd mean = Eigen::VectorXd::Zero(k), sd = Eigen::VectorXd::Ones(k);
  for (int j = 0; j < k; ++j) {
    double s = 0, s2 = 0;
    for (Eigen::Index i = 0; i < n; ++i) s += x[static_cast<std::size_t>(i) * k + j];
    mean[j] = s / static_cast<double>(n);
    for (Eigen::Index i = 0; i < n; ++i) {
      const double d = x[static_cast<std::size_t>(i) * k + j] - mean[j];
      s2 += d * d;
    }
    sd[j] = std::sqrt(s2 / static_cast<double>(n));
  }
  Eigen::MatrixXd a(n, k + 1);
  for (Eigen::Index i = 0; i < n; ++i) {
    a(i, 0) = 1.0;
    for (int j = 0; j < k; ++j) {
      // A constant column carries no information: zero it (its weight stays 0).
      a(i, j + 1) =
          sd[j] > 1e-12 ? (x[static_cast<std::size_t>(i) * k + j] - mean[j]) / sd[j] : 0.0;
    }
  }
  const Eigen::Map<const Eigen::VectorXd> t(y.data(), n);
  Eigen::VectorXd w = Eigen::VectorXd::Zero(k + 1);
  Eigen::VectorXd reg = Eigen::VectorXd::Constant(k + 1, l2);
  reg[0] = 0.0;
  reg += Eigen::VectorXd::Constant(k + 1, 1e-9);  // keeps the Hessian definite (constant columns)
  auto loss = [&](const Eigen::VectorXd& v) {
    const Eigen::VectorXd z = a * v;
    double l = 0.0;
    for (Eigen::Index i = 0; i < n; ++i) {
      // log(1 + e^z) - t z, computed stably.
      const double zi = z[i];
      l += (zi > 0 ? zi + std::log1p(std::exp(-zi)) : std::log1p(std::exp(zi))) - t[i] * zi;
    }
    return l + 0.5 * (reg.array() * v.array().square()).sum();
  };
  double cur = loss(w);
  for (int it = 0; it < max_iterations; ++it) {
    const Eigen::VectorXd z = a * w;
    const Eigen::VectorXd p = (1.0 + (-z.array()).exp()).inverse().matrix();
    const Eigen::VectorXd g = a.transpose() * (p - t) + (reg.array() * w.array()).matrix();
    const Eigen::VectorXd h = (p.array() * (1.0 - p.array())).matrix();
    Eigen::MatrixXd hess = a.transpose() * h.asDiagonal() * a;
    hess.diagonal() += reg;
    const Eigen::VectorXd step = hess.ldlt().solve(g);
    // Newton with step halving: the loss is convex, so a shorter step always helps eventually.
    double scale = 1.0, next = 0.0;
    Eigen::VectorXd trial;
    for (int h2 = 0; h2 < 30; ++h2, scale *= 0.5) {
      trial = w - scale * step;
      next = loss(trial);
      if (next <= cur) break;
    }
    fit.iterations = it + 1;
    const double change = std::abs(cur - next);
    if (next <= cur) w = trial, cur = next;
    if (change < 1e-10 * (1.0 + std::abs(cur)) || step.norm() * scale < 1e-10) {
      fit.converged = true;
      break;
    }
  }
  fit.loss = cur;
  fit.bias = w[0];
  for (int j = 0; j < k; ++j) {
    if (sd[j] <= 1e-12) continue;
    fit.weight[static_cast<std::size_t>(j)] = w[j + 1] / sd[j];
    fit.bias -= w[j + 1] * mean[j] / sd[j];
  }
  return fit;
}

}  // namespace anomnovic::training
