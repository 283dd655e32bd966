import glob
import hashlib
import os
import sys
import tempfile

# Inductor's on-disk cache does not key on custom-op schemas: a cache filled by an older
# build of the extension replays calls with the old arguments. Key the cache on the
# extension binary itself (unless the caller chose a cache folder).
if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
    _so = sorted(glob.glob(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "articu_ops", "_C*.so")))
    _key = hashlib.sha1(open(_so[0], "rb").read()).hexdigest()[:16] if _so else "none"
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), f"articu_inductor_{_key}")

import pytest  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))]


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


@pytest.fixture(autouse=True)
def _keep_thread_count():
    """A training run inside a test sets torch's thread count for the whole process; later tests
    would then run oversubscribed (many-fold slower on a loaded 2-core machine): restore it."""
    n = torch.get_num_threads()
    yield
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
