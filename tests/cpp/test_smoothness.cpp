// articu::smoothness and articu::normal_terms from C++: known answers through
// the C++ API and the gradients of the C++ autograd against central differences.
#include "test_util.h"

#include <articu/ops.h>

#include <cmath>

namespace {

using articu_test::all_close;
using articu_test::central_difference;
using articu_test::f64;

class FusedTerms : public testing::TestWithParam<c10::DeviceType> {
 protected:
  void SetUp() override { ARTICU_SKIP_IF_UNAVAILABLE(GetParam()); }
  c10::Device dev() const { return GetParam(); }
};

TEST_P(FusedTerms, SmoothnessOfARampWithoutEdges) {
  // disp [[1, 2], [3, 4]], flat image and prior (weights 1): mean 2.5, so both terms are
  // mean |d_x| + mean |d_y| = (1 + 2) / (2.5 + 1e-7).
  auto disp = at::tensor({1.0, 2.0, 3.0, 4.0}, f64(dev())).view({1, 1, 2, 2});
  auto flat = at::full({1, 1, 2, 2}, 0.3, f64(dev()));
  auto [s, d, stats] = articu::smoothness(disp, flat, flat, 1.0);
  const double want = 3.0 / (2.5 + 1e-7);
  EXPECT_TRUE(all_close(s, at::full({1}, want, at::kDouble), 0, 1e-14));
  EXPECT_TRUE(all_close(d, at::full({1}, want, at::kDouble), 0, 1e-14));
  EXPECT_EQ(stats.size(1), 10);  // the stats row carries both losses for the backward
}

TEST_P(FusedTerms, SmoothnessGradientMatchesCentralDifferences) {
  auto gen = at::make_generator<at::CPUGeneratorImpl>(3);
  auto disp = (at::rand({2, 1, 4, 5}, gen, at::kDouble) + 0.2).to(dev());
  auto image = at::rand({2, 3, 4, 5}, gen, at::kDouble).to(dev());
  auto prior = (at::rand({2, 1, 4, 5}, gen, at::kDouble) * 3 + 1).to(dev());
  auto loss = [&](const at::Tensor& x) {
    auto [s, d, stats] = articu::smoothness(x, image, prior, 0.7);
    return (s * at::tensor({1.0, 0.5}, f64(dev()))).sum() + (2 * d).sum();
  };
  auto x = disp.clone().requires_grad_();
  loss(x).backward();
  auto probe = disp.cpu().contiguous();
  auto numeric = central_difference([&] { return loss(probe.to(dev())).item<double>(); }, probe, 1e-6);
  EXPECT_TRUE(all_close(x.grad(), numeric, 1e-6, 1e-8));
}

TEST_P(FusedTerms, NormalTermsKnownAnswers) {
  // NC of (0, 0, 2) and (0, 1, 1): 1 - 1/sqrt(2). CH under K^-1 = I with normal (0, -1, 0):
  // h = |D (-v)| = 2 v at depth 2, loss |2 v - 1.5|.
  const int H = 3, W = 2;
  auto est = at::zeros({1, 3, H, W}, f64(dev()));
  est.select(1, 2).fill_(2.0);
  auto prior = at::zeros({1, 3, H, W}, f64(dev()));
  prior.select(1, 1).fill_(1.0);
  prior.select(1, 2).fill_(1.0);
  auto [nc, nc_valid, ch0, ch0_valid] = articu::normal_terms(est, prior);
  EXPECT_TRUE(all_close(nc, at::full({1, 1, H, W}, 1 - 1 / std::sqrt(2.0), at::kDouble), 0, 1e-14));
  EXPECT_TRUE(nc_valid.all().item<bool>());
  EXPECT_EQ(ch0.numel(), 0);

  auto ground_normal = at::zeros({1, 3, H, W}, f64(dev()));
  ground_normal.select(1, 1).fill_(-1.0);
  auto depth = at::full({1, 1, H, W}, 2.0, f64(dev()));
  auto K_inv = at::eye(3, f64(dev())).view({1, 3, 3});
  auto ground = at::ones({1, 1, H, W}, f64(dev()).dtype(at::kBool));
  auto h_gt = at::full({1}, 1.5, f64(dev()));
  auto [nc1, nc1_valid, ch, ch_valid] =
      articu::normal_terms(ground_normal, std::nullopt, std::nullopt, depth, K_inv, ground, h_gt);
  auto v = at::arange(H, at::kDouble).view({1, 1, H, 1}).expand({1, 1, H, W});
  EXPECT_TRUE(all_close(ch, (2 * v - 1.5).abs(), 0, 1e-14));
  EXPECT_TRUE(ch_valid.all().item<bool>());
}

TEST_P(FusedTerms, NormalTermsGradientsMatchCentralDifferences) {
  auto gen = at::make_generator<at::CPUGeneratorImpl>(5);
  auto est = at::randn({2, 3, 3, 4}, gen, at::kDouble).to(dev());
  auto prior = at::randn({2, 3, 3, 4}, gen, at::kDouble).to(dev());
  auto depth = (at::rand({2, 1, 3, 4}, gen, at::kDouble) * 5 + 1).to(dev());
  auto K_inv = (at::eye(3, at::kDouble) * 0.1 + at::rand({2, 3, 3}, gen, at::kDouble) * 0.01).to(dev());
  auto ground = (at::rand({2, 1, 3, 4}, gen, at::kDouble) > 0.3).to(dev());
  auto h_gt = at::tensor({1.2, 0.8}, f64(dev()));
  std::vector<at::Tensor> inputs = {est, prior, depth, K_inv, h_gt};
  auto loss = [&](const std::vector<at::Tensor>& x) {
    auto [nc, nc_valid, ch, ch_valid] = articu::normal_terms(x[0], x[1], std::nullopt, x[2], x[3], ground, x[4]);
    return nc.sum() + (ch * at::linspace(0.5, 1.5, ch.numel(), f64(dev())).view(ch.sizes())).sum();
  };
  std::vector<at::Tensor> leaves;
  for (auto& t : inputs) leaves.push_back(t.clone().requires_grad_());
  loss(leaves).backward();
  for (size_t k = 0; k < inputs.size(); ++k) {
    std::vector<at::Tensor> probe;
    for (auto& t : inputs) probe.push_back(t.cpu().contiguous());
    auto numeric = central_difference(
        [&] {
          std::vector<at::Tensor> on_dev;
          for (auto& t : probe) on_dev.push_back(t.to(dev()));
          return loss(on_dev).item<double>();
        },
        probe[k], 1e-6);
    EXPECT_TRUE(all_close(leaves[k].grad(), numeric, 1e-6, 1e-7)) << "input " << k;
  }
}

INSTANTIATE_TEST_SUITE_P(Devices, FusedTerms, testing::ValuesIn(articu_test::devices()), articu_test::device_name);

}  // namespace
