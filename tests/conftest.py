import sys
from pathlib import Path

# Test helpers (e.g. memory_reference) import as top-level modules.
sys.path.insert(0, str(Path(__file__).parent))
