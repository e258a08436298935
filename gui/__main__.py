"""``python -m gui [SEQ|SCENE] [--session PATH]``: the editor without the liquidctl CLI."""
import sys

from .app import _cli

sys.exit(_cli())
