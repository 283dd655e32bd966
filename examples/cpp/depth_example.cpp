// depth_example MODEL INTRINSICS IMAGE_DIR OUT_DIR
//
// MODEL: depth.pt of `python -m train.export`; INTRINSICS: its intrinsics.txt (per line
// "camera H W fx 0 cx 0 fy cy 0 0 1", the export resolution); IMAGE_DIR/<camera>.png (or .jpg):
// one image per camera, resized to the export resolution. Writes OUT_DIR/<camera>_depth.png
// (16-bit, millimetres, 0 = none) and OUT_DIR/<camera>_normals.png (8-bit, (n + 1) / 2), the
// normals computed by the articu::depth_to_normals op, called through the dispatcher.
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/script.h>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

namespace fs = std::filesystem;

struct Camera {
  std::string name;
  int H = 0, W = 0;
  float K[9];
};

static std::vector<Camera> read_intrinsics(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw std::runtime_error(path + ": cannot open the intrinsics file");
  std::vector<Camera> cams;
  std::string line;
  while (std::getline(in, line)) {
    if (line.empty()) continue;
    std::istringstream s(line);
    Camera c;
    s >> c.name >> c.H >> c.W;
    for (float& v : c.K) s >> v;
    if (!s || c.H <= 0 || c.W <= 0)
      throw std::runtime_error(path + ": expected 'name H W fx 0 cx 0 fy cy 0 0 1' per line, got '" + line + "'");
    if (!cams.empty() && (c.H != cams[0].H || c.W != cams[0].W))
      throw std::runtime_error(path + ": camera " + c.name + " has another size than " + cams[0].name);
    cams.push_back(c);
  }
  if (cams.empty()) throw std::runtime_error(path + ": no cameras");
  return cams;
}

static cv::Mat read_image(const fs::path& dir, const std::string& name, int H, int W) {
  for (const char* ext : {".png", ".jpg", ".jpeg"}) {
    fs::path p = dir / (name + ext);
    if (!fs::exists(p)) continue;
    cv::Mat bgr = cv::imread(p.string(), cv::IMREAD_COLOR);
    if (bgr.empty()) throw std::runtime_error(p.string() + ": unreadable image (expected an 8-bit PNG or JPEG)");
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    if (rgb.rows != H || rgb.cols != W) cv::resize(rgb, rgb, cv::Size(W, H), 0, 0, cv::INTER_AREA);
    return rgb;
  }
  throw std::runtime_error((dir / (name + ".png")).string() + ": missing image of camera " + name);
}

int main(int argc, char** argv) try {
  if (argc != 5) {
    std::cerr << "usage: " << argv[0] << " MODEL INTRINSICS IMAGE_DIR OUT_DIR\n";
    return 2;
  }
  const std::vector<Camera> cams = read_intrinsics(argv[2]);
  torch::jit::Module model = torch::jit::load(argv[1]);
  model.eval();
  const int H = cams[0].H, W = cams[0].W;  // the traced graph's input size
  const int64_t n = static_cast<int64_t>(cams.size());
  torch::Tensor images = torch::empty({n, 3, H, W}, torch::kFloat32);
  torch::Tensor K = torch::empty({n, 3, 3}, torch::kFloat32);
  for (int64_t i = 0; i < n; ++i) {
    cv::Mat rgb = read_image(argv[3], cams[i].name, H, W);
    torch::Tensor t =
        torch::from_blob(rgb.data, {H, W, 3}, torch::kUInt8).permute({2, 0, 1}).to(torch::kFloat32) / 255.0;
    images[i].copy_(t);
    K[i].copy_(torch::from_blob(const_cast<float*>(cams[i].K), {3, 3}, torch::kFloat32));
  }
  torch::NoGradGuard no_grad;
  torch::Tensor depth = model.forward({images, K}).toTensor().contiguous();  // (n, 1, H, W) metres

  // Normals of the predicted depth: the articu op, looked up in the dispatcher by name.
  auto op = c10::Dispatcher::singleton()
                .findSchemaOrThrow("articu::depth_to_normals", "")
                .typed<at::Tensor(const at::Tensor&, const at::Tensor&)>();
  torch::Tensor normals = op.call(depth, torch::linalg_inv(K)).contiguous();  // (n, 3, H, W)

  fs::create_directories(argv[4]);
  for (int64_t i = 0; i < n; ++i) {
    torch::Tensor mm = (depth[i][0] * 1000.0).round();
    mm = torch::where((mm > 0) & (mm < 65535.5), mm, torch::zeros_like(mm)).to(torch::kInt32).to(torch::kUInt16);
    mm = mm.contiguous();
    cv::Mat d16(H, W, CV_16UC1, mm.data_ptr());
    fs::path out = fs::path(argv[4]) / (cams[i].name + "_depth.png");
    if (!cv::imwrite(out.string(), d16)) throw std::runtime_error(out.string() + ": cannot write");
    torch::Tensor rgb =
        ((normals[i] + 1) * 0.5 * 255.0 + 0.5).clamp(0, 255).to(torch::kUInt8).permute({1, 2, 0}).contiguous();
    cv::Mat n8(H, W, CV_8UC3, rgb.data_ptr()), bgr;
    cv::cvtColor(n8, bgr, cv::COLOR_RGB2BGR);
    out = fs::path(argv[4]) / (cams[i].name + "_normals.png");
    if (!cv::imwrite(out.string(), bgr)) throw std::runtime_error(out.string() + ": cannot write");
  }
  std::cout << "depth_example: " << n << " camera(s) at " << W << "x" << H << ", depth " << depth.min().item<float>()
            << ".." << depth.max().item<float>() << " m\n";
  return 0;
} catch (const std::exception& e) {
  std::cerr << "depth_example: error: " << e.what() << "\n";
  return 1;
}
