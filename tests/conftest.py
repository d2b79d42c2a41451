import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
torch.set_num_threads(1)
warnings.filterwarnings("ignore", message=".*reward functions were updated.*")
