"""ar-puppeteer: puppeteer a robot arm from a browser (desktop or WebXR) over zenoh."""

from ar_puppeteer.core.errors import ArPuppeteerError

__all__ = ["ArPuppeteerError"]
__version__ = "0.1.0"
