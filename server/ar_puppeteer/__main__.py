"""`python -m ar_puppeteer <command>`: the same dispatcher as the `ar-puppeteer` script."""

from ar_puppeteer.cli import run

run()
