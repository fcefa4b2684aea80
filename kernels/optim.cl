// Optimizer updates, in place on the device. Hyper-parameters come from a
// small device buffer that the host rewrites each step (learning-rate
// schedules, Adam's bias corrections), so the recorded launches never change.

// hyper: lr, beta1, beta2, eps, 1 - beta1^t, 1 - beta2^t, weight_decay
__kernel void adam(CLG_PARAMS_adam) {
  const int i = flat_global_id();
  if (i >= n) return;
  const real lr = hyper[0], b1 = hyper[1], b2 = hyper[2], eps = hyper[3];
  const real bc1 = hyper[4], bc2 = hyper[5], wd = hyper[6];
  const real gi = g[i] + wd * p[i];
  const real mi = b1 * m[i] + ((real)1 - b1) * gi;
  const real vi = b2 * v[i] + ((real)1 - b2) * gi * gi;
  m[i] = mi;
  v[i] = vi;
  // Same order of operations as torch.optim.Adam: eps is added to the
  // bias-corrected square root.
  p[i] -= (lr / bc1) * mi / (sqrt(vi) / sqrt(bc2) + eps);
}

// hyper: lr, momentum, weight_decay
__kernel void sgd_momentum(CLG_PARAMS_sgd_momentum) {
  const int i = flat_global_id();
  if (i >= n) return;
  const real lr = hyper[0], mom = hyper[1], wd = hyper[2];
  const real gi = g[i] + wd * p[i];
  const real b = mom * buf[i] + gi;
  buf[i] = b;
  p[i] -= lr * b;
}
