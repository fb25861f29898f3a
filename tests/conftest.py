import os

os.environ.setdefault("CI", "true")  # rerun: no analytics, nothing under ~/.config
os.environ.setdefault("RERUN_DISABLE_ANALYTICS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
