import os
import warnings

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
warnings.filterwarnings("ignore", message="Brax System, piplines")
warnings.filterwarnings("ignore", message="Failed to import")
