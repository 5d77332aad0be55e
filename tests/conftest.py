import os
import warnings

# offline everywhere: nothing in the tests may reach a model hub or wandb's servers
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
