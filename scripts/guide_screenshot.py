"""Take docs/guidance-page.png: the guidance page during a guided run (paper preset grid), in Debian's
headless Chromium at 1280x800. A person's marks and a selected predator are clicked through the page.

    PYTHONPATH=. .venv/bin/python scripts/guide_screenshot.py [OUT.png]
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import dataclasses

    import torch
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from rl.config import load_toml
    from rl.train import Trainer

    torch.set_num_threads(1)
    out = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "docs" / "guidance-page.png")
    cfg = dataclasses.replace(
        load_toml("paper"),
        guidance="web",
        replay="aper",
        runs_dir=tempfile.mkdtemp(),
        name="paper-R-web",
        record=False,
        progress=False,
        tensorboard=False,
        epochs=2,
    )
    tr = Trainer(cfg, log=lambda *a: None)
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for f in (
        "--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking "
        "--disable-component-update --disable-sync --window-size=1280,800"
    ).split():
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={tempfile.mkdtemp()}")
    drv = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
    try:
        drv.get(tr.guidance.server.url)
        time.sleep(1)
        threading.Thread(target=tr.run, daemon=True).start()
        drv.find_element("id", "pace").send_keys("10")
        time.sleep(2.5)
        drv.find_element("id", "pause").click()
        time.sleep(0.5)
        s = drv.execute_script("return window.kbsGuide.last")
        (pr, pc) = s["prey"]["prey_0"]
        held = {tuple(p) for p in s["predators"].values()}
        for r, c in [(pr - 1, pc), (pr + 1, pc), (pr, pc - 1), (pr, pc + 1)]:
            if 0 <= r < 10 and 0 <= c < 10 and (r, c) not in held:
                drv.find_element("css selector", f'.cell[data-r="{r}"][data-c="{c}"]').click()
                time.sleep(0.1)
        # the predator nearest an edge, so the page shows an illegal option and why
        edge = min(
            s["predators"],
            key=lambda n: min(
                s["predators"][n][0], 9 - s["predators"][n][0], s["predators"][n][1], 9 - s["predators"][n][1]
            ),
        )
        drv.find_element("css selector", f'#predators button[data-agent="{edge}"]').click()
        time.sleep(0.6)
        drv.save_screenshot(str(out))
        print(f"wrote {out}")
    finally:
        drv.quit()
        tr.guidance.close()


if __name__ == "__main__":
    main()
