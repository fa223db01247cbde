"""Helpers of the viewer tests and benchmark: free loopback ports, headless Chromium from Debian."""

from __future__ import annotations

from pathlib import Path

from flexserve.testing import free_port  # noqa: F401 - re-exported for the viewer tests

CHROMIUM = Path("/usr/bin/chromium")
#: flags for a headless Chromium that contacts nothing but the page (no updates, sync or other phoning home)
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
)
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"


#: values of the GUI inputs whose rows carry the labels (Viser rows: <label> ... <input> in one flex
#: row), read in one synchronous evaluation so that they come from the same rendered tick
_READ_FIELDS_JS = """(labels) => {
  const values = {};
  for (const element of document.querySelectorAll('label')) {
    const label = element.innerText.trim();
    if (!labels.includes(label) || label in values) continue;
    const row = element.closest('.mantine-Flex-root');
    const input = row && row.querySelector('input');
    if (input) values[label] = input.value;
  }
  return values;
}"""


def launch_chromium(playwright, user_data_dir: Path, width: int = 1280, height: int = 800):
    """A persistent headless Chromium context on a fresh profile (never `playwright install`)."""
    return playwright.chromium.launch_persistent_context(
        str(user_data_dir), executable_path=str(CHROMIUM), args=list(CHROMIUM_FLAGS), headless=True,
        viewport={"width": width, "height": height},
    )


def read_fields(page, labels: list[str]) -> dict[str, str]:
    """The texts shown in the GUI fields with these labels, from one rendered state (missing: absent)."""
    return page.evaluate(_READ_FIELDS_JS, labels)


def read_field(page, label: str) -> str | None:
    """The text shown in the GUI field labelled ``label`` (None if there is no such field)."""
    return read_fields(page, [label]).get(label)
