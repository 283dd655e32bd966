"""train.export: TorchScript and ONNX of the depth network against PyTorch; the libtorch + OpenCV C++ example."""
import json
import subprocess

import numpy as np
import pytest
import torch
from PIL import Image

import articu_ops
from model_fixtures import REPO, cmake_env, installed_cmake_package, opencv_dev_installed, torch_cmake_prefix, \
    write_checkpoint
from train import export as X
from train.checkpoint import load_model

H, W = 32, 64


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    ckpt = write_checkpoint(root / "run", "car_6cam", H, W, seed=3)
    out = root / "out"
    assert X.main(["--checkpoint", str(ckpt), "--out", str(out)]) == 0
    model, _ = load_model(str(ckpt))
    return ckpt, out, model.eval()


def reference(model, images, K):
    with torch.no_grad():
        net = model.depth_net
        return net.depth(net(images)[0], K, images.shape[-1])


def inputs(n, seed):
    g = torch.Generator().manual_seed(seed)
    from articu_ops.rig import load_rig
    K = load_rig("car_6cam").intrinsics(H, W, torch.float32)
    idx = torch.arange(n) % K.shape[0]
    return torch.rand(n, 3, H, W, generator=g), K[idx].contiguous()


def test_torchscript_matches_pytorch_on_new_inputs(exported):
    _, out, model = exported
    ts = torch.jit.load(str(out / "depth.pt"))
    for n, seed in ((6, 1), (2, 2)):                    # another batch size than the trace's
        images, K = inputs(n, seed)
        want = reference(model, images, K)
        with torch.no_grad():
            got = ts(images, K)
        assert got.shape == (n, 1, H, W)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_onnx_matches_pytorch_with_onnxruntime(exported):
    ort = pytest.importorskip("onnxruntime")
    _, out, model = exported
    sess = ort.InferenceSession(str(out / "depth.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["images", "K"]
    for n, seed in ((6, 4), (3, 5)):
        images, K = inputs(n, seed)
        want = reference(model, images, K)
        got = torch.from_numpy(sess.run(["depth"], {"images": images.numpy(), "K": K.numpy()})[0])
        assert got.shape == (n, 1, H, W)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    info = json.loads((out / "export.json").read_text())
    assert info["height"] == H and info["width"] == W and info["onnx_max_rel_error"] < 1e-4


def test_intrinsics_file_is_the_rigs_at_the_export_size(exported):
    _, out, model = exported
    K = model.rig.intrinsics(H, W, torch.float64)
    lines = (out / "intrinsics.txt").read_text().split("\n")[:-1]
    assert [l.split()[0] for l in lines] == list(model.rig.camera_names)
    for c, l in enumerate(lines):
        f = l.split()
        assert (int(f[1]), int(f[2])) == (H, W)
        assert np.allclose([float(v) for v in f[3:]], K[c].flatten().numpy(), rtol=1e-7)


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert X.main(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.pt: no such file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cpp_example_builds_runs_and_matches(exported, tmp_path):
    if not opencv_dev_installed():
        pytest.skip("OpenCV's C++ development package is missing (Debian libopencv-dev; scripts/setup.sh installs it)")
    prefix = installed_cmake_package()
    _, out, model = exported
    build = tmp_path / "build"
    env = cmake_env()
    for cmd in (["cmake", "-S", str(REPO / "examples" / "cpp"), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release",
                 f"-DCMAKE_PREFIX_PATH={prefix};{torch_cmake_prefix()}"],
                ["cmake", "--build", str(build), "-j", "2"]):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        assert r.returncode == 0, f"{' '.join(cmd)}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    images, K = inputs(6, 7)
    images = (images * 255).round() / 255                # what 8-bit files hold
    img_dir = tmp_path / "images"
    img_dir.mkdir()
    for c, name in enumerate(model.rig.camera_names):
        Image.fromarray((images[c] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()).save(img_dir / f"{name}.png")
    res = tmp_path / "res"
    r = subprocess.run([str(build / "depth_example"), str(out / "depth.pt"), str(out / "intrinsics.txt"), str(img_dir),
                        str(res)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "6 camera(s) at 64x32" in r.stdout
    want = reference(model, images, K)
    normals = articu_ops.depth_to_normals(want, torch.linalg.inv(K))
    for c, name in enumerate(model.rig.camera_names):
        mm = np.array(Image.open(res / f"{name}_depth.png")).astype(np.int64)
        assert np.abs(mm - np.round(want[c, 0].numpy() * 1000)).max() <= 1
        n8 = np.array(Image.open(res / f"{name}_normals.png")).astype(np.int64)
        ref = np.round(((normals[c] + 1) * 0.5 * 255).clamp(0, 255).permute(1, 2, 0).numpy())
        assert np.abs(n8 - ref).max() <= 1
    # Bad input: a missing camera image names the file.
    (img_dir / f"{model.rig.camera_names[2]}.png").unlink()
    r = subprocess.run([str(build / "depth_example"), str(out / "depth.pt"), str(out / "intrinsics.txt"), str(img_dir),
                        str(res)], capture_output=True, text=True)
    assert r.returncode == 1 and f"{model.rig.camera_names[2]}.png: missing image" in r.stderr


# ---------------------------------------------------------------- pretrained encoders (model.weights)

def test_imagenet_weights_come_from_the_local_torch_hub_cache(tmp_path, monkeypatch):
    import torchvision
    from train.nets import resnet_encoder
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    want = tmp_path / "th" / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    with pytest.raises(FileNotFoundError, match=f"{want}.* not found. Put torchvision's ImageNet ResNet-18 weights"):
        resnet_encoder(18, 1, "batch", "imagenet")
    torch.manual_seed(11)
    ref = torchvision.models.resnet18(weights=None)
    want.parent.mkdir(parents=True)
    torch.save(ref.state_dict(), want)
    enc = resnet_encoder(18, 1, "batch", "imagenet")
    torch.testing.assert_close(enc.conv1.weight, ref.conv1.weight, rtol=0, atol=0)
    torch.testing.assert_close(enc.layer4[1].bn2.running_var, ref.layer4[1].bn2.running_var, rtol=0, atol=0)
    pose = resnet_encoder(18, 2, "batch", "imagenet")       # two stacked frames: filters repeated, halved
    torch.testing.assert_close(pose.conv1.weight, ref.conv1.weight.repeat(1, 2, 1, 1) / 2)
    with pytest.raises(FileNotFoundError, match="resnet34-b627a593.pth not found"):
        resnet_encoder(34, 1, "batch", "imagenet")
    with pytest.raises(FileNotFoundError, match=r"model.weights='/nope.pth': no such file"):
        resnet_encoder(18, 1, "batch", "/nope.pth")
