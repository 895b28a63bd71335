"""The headset path: the WebXR page's HTTPS/WSS server and its TLS certificate."""
