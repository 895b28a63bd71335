// WebSocket link to the leader: reconnects after a drop, stops for good on a token refusal.

export const CLOSE_BAD_TOKEN = 4403;

export class Link {
  constructor(url, handlers) {
    this.url = url;
    this.handlers = handlers;   // {onHello, onStatus, onState(text, cls), onScene, onBinary}
    this.ws = null;
    this.seq = 0;
    this.refused = null;        // reason string once the server refused the token
    this.retryMs = 500;
    this.reconnects = 0;
    this.open = false;
    this.connect();
  }

  connect() {
    const ws = new WebSocket(this.url);
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    ws.onopen = () => {
      this.open = true;
      this.retryMs = 500;
      this.handlers.onState('Server: connected', 'ok');
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data !== 'string') {   // camera images (cameras.js)
        if (this.handlers.onBinary) this.handlers.onBinary(ev.data);
        return;
      }
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      if (msg.t === 'hello') this.handlers.onHello(msg);
      else if (msg.t === 'status') this.handlers.onStatus(msg);
      else if (msg.t === 'scene' && this.handlers.onScene) this.handlers.onScene(msg);
    };
    ws.onclose = (ev) => {
      this.open = false;
      if (ev.code === CLOSE_BAD_TOKEN) {
        this.refused = ev.reason || 'wrong token';
        this.handlers.onState(`Server refused: ${this.refused}`, 'bad');
        return;
      }
      this.handlers.onState(`Server: connection lost, retrying in ${(this.retryMs / 1000).toFixed(1)} s`, 'wait');
      setTimeout(() => { this.reconnects += 1; this.connect(); }, this.retryMs);
      this.retryMs = Math.min(this.retryMs * 2, 4000);
    };
  }

  send(obj) {
    if (!this.open || this.ws.readyState !== WebSocket.OPEN) return false;
    if (this.ws.bufferedAmount > 64 * 1024) return false;  // never queue stale poses
    obj.seq = ++this.seq;
    obj.ms = performance.now();
    this.ws.send(JSON.stringify(obj));
    return true;
  }
}
