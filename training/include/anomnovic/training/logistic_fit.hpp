// logistic_fit.hpp: L2-regularised logistic regression by Newton's method (Eigen), for the
// localizer's learned score (LocalizeConfig::rescore, fitted by `anomnovic-train localize`).
//
//   LogisticFit m = fit_logistic(x, k, y, 1.0);   // x: n rows of k features, y: labels in [0, 1]
//   double p = 1 / (1 + exp(-(m.bias + dot(m.weight, row))));
//
// The features are standardised (mean 0, standard deviation 1; a constant feature gets weight 0)
// for the fit, the L2 penalty l2 * |w|^2 / 2 applies to the standardised weights (not the bias),
// and the result is folded back to raw features. Soft labels (e.g. the fraction of IoU thresholds
// a box meets) are allowed: the loss is the binary cross-entropy summed over the rows.
#pragma once

#include <vector>

namespace anomnovic::training {

struct LogisticFit {
  std::vector<double> weight;  // k raw-feature weights
  double bias = 0.0;
  int iterations = 0;
  bool converged = false;
  double loss = 0.0;  // cross-entropy sum + penalty at the solution
};

LogisticFit fit_logistic(const std::vector<float>& x, int k, const std::vector<double>& y,
                         double l2, int max_iterations = 50);

}  // namespace anomnovic::training
