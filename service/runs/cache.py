"""Where a run's reusable work is kept between processes: one root, ``$SHEPHERD_CACHE``.

Under it: ``guide_q/`` (Q^G's fits), ``guide_check/`` (a guide's measured success),
``roa/`` (the supervisor's estimates) and ``inductor/`` (torch.compile's kernels for the
compiled update). Everything under it can be deleted; it is made again, only slower.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

INDUCTOR_ENV = "TORCHINDUCTOR_CACHE_DIR"


def cache_root() -> Path:
    """``$SHEPHERD_CACHE``, or ``~/.cache/shepherd`` when it is unset."""
    return Path(os.environ.get("SHEPHERD_CACHE") or Path.home() / ".cache" / "shepherd")


def inductor_default() -> str:
    """Inductor's own default cache folder (a per-user folder under the system's temp dir)."""
    try:  # torch's own answer where this version has it (a private module)
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except ImportError:  # the rule it has followed since torch 2.0
        import getpass
        import tempfile

        user = re.sub(r'[\\/:*?"<>|]', "_", getpass.getuser())
        return os.path.join(tempfile.gettempdir(), "torchinductor_" + user)
    return default_cache_dir()


def use_compile_cache() -> Path:
    """Point torch.compile's inductor cache at ``$SHEPHERD_CACHE/inductor`` for this process.

    Inductor's default lives under /tmp, which many machines clear at boot, so every new
    machine or reboot would pay the whole compile again (20 s to 2 min on two cores); under
    the cache root a later process compiles in about 10 s. A folder the user chose
    (``TORCHINDUCTOR_CACHE_DIR`` set to anything but inductor's default) is kept.
    Called before the first compile: inductor reads the variable when it first needs it.
    """
    chosen = os.environ.get(INDUCTOR_ENV)
    if chosen and chosen != inductor_default():
        return Path(chosen)
    folder = cache_root() / "inductor"
    folder.mkdir(parents=True, exist_ok=True)
    os.environ[INDUCTOR_ENV] = str(folder)
    return folder
