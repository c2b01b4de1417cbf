"""report.html in a real headless browser (Debian's chromium + chromedriver through selenium):
the page loads without console errors, every figure renders, clicking a header sorts its table.

Install the browser with ``bash .ci/install_browser.sh``; without it the test skips with the reason."""
from __future__ import annotations

import shutil

import pytest
from report_fixtures import write_sweep

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--no-first-run", "--disable-dev-shm-usage"]


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None or DRIVER is None:
        pytest.skip("no chromium/chromedriver installed (bash .ci/install_browser.sh installs Debian's)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install selenium)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    yield drv
    drv.quit()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    from jaxeval.report import cli, paper

    root = tmp_path_factory.mktemp("browser")
    sweep = write_sweep(root / "multirun" / "scenes")
    res = cli.report([sweep], root / "report", paper.ReportConfig(bootstrap=50))
    return res["html"]


def test_report_loads_renders_and_sorts(browser, page):
    from selenium.webdriver.common.by import By

    browser.get(page.resolve().as_uri())
    assert browser.title == "jaxeval report"
    imgs = browser.find_elements(By.TAG_NAME, "img")
    assert len(imgs) >= 9
    widths = browser.execute_script(
        "return Array.from(document.images).map(function (i) { return i.complete ? i.naturalWidth : 0; });")
    assert all(w > 0 for w in widths), widths
    # errors logged by the page itself (a broken script, a failed image) show in the console log
    errors = [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    assert not errors, errors
    # sort the verdict table by its "model" column: ascending, then descending
    table = browser.find_element(By.ID, "verdict-table")
    heads = table.find_elements(By.TAG_NAME, "th")
    names = [h.get_attribute("textContent") for h in heads]
    assert "model" in names, names[:6]
    col = names.index("model")

    def column():
        return [r.find_elements(By.TAG_NAME, "td")[col].get_attribute("textContent")
                for r in table.find_element(By.TAG_NAME, "tbody").find_elements(By.TAG_NAME, "tr")]

    before = column()
    heads[col].click()
    asc = column()
    assert asc == sorted(before, key=str.lower) and heads[col].get_attribute("data-order") == "asc"
    heads[col].click()
    assert column() == sorted(before, key=str.lower, reverse=True)
    # numeric sort on a figure's data table (not lexicographic)
    data = browser.find_element(By.ID, "data-scenes_chamfer".replace("_", "-"))
    dh = data.find_elements(By.TAG_NAME, "th")
    j = [h.get_attribute("textContent") for h in dh].index("cd_mm_median")
    dh[j].click()
    vals = [float(r.find_elements(By.TAG_NAME, "td")[j].get_attribute("data-v"))
            for r in data.find_element(By.TAG_NAME, "tbody").find_elements(By.TAG_NAME, "tr")]
    assert vals == sorted(vals) and len(vals) == 8
    # a model links to its worst objects, which link to the scene picture
    link = table.find_element(By.LINK_TEXT, "inflated")
    assert link.get_attribute("href").endswith("#worst-inflated")
    assert browser.find_element(By.ID, "worst-inflated")
    pics = browser.find_elements(By.CSS_SELECTOR, "figure[id^=scene-] img")
    assert len(pics) == 8
