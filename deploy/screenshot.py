#!/usr/bin/env python3
"""A screenshot of the coordinator's page behind its token, by headless Chromium.

    python3 deploy/screenshot.py http://127.0.0.1:9100/ deploy/token.env page.png

Chromium cannot send a header from its command line, so a proxy on a free loopback port adds
`authorization: Bearer <token>` (read from the env file's COORDINATOR_TOKEN line) to each
request; the token never goes into a URL. Exits 3 without Chromium.
"""
import http.client
import http.server
import shutil
import subprocess
import sys
import tempfile
import threading
import urllib.parse


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    url, env_file, out = sys.argv[1:]
    token = next(
        (line.split("=", 1)[1].strip() for line in open(env_file) if line.startswith("COORDINATOR_TOKEN=")),
        None,
    )
    if not token:
        sys.exit(f"{env_file} has no COORDINATOR_TOKEN= line")
    browser = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
    if browser is None:
        print("no chromium on the PATH", file=sys.stderr)
        sys.exit(3)
    target = urllib.parse.urlsplit(url)

    class Proxy(http.server.BaseHTTPRequestHandler):
        def forward(self):
            length = int(self.headers.get("content-length") or 0)
            body = self.rfile.read(length) if length else None
            c = http.client.HTTPConnection(target.hostname, target.port, timeout=10)
            c.request(self.command, self.path, body, {"authorization": f"Bearer {token}"})
            r = c.getresponse()
            data = r.read()
            self.send_response(r.status)
            for k, v in r.getheaders():
                if k.lower() not in ("transfer-encoding", "connection", "content-length"):
                    self.send_header(k, v)
            self.send_header("content-length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        do_GET = do_POST = forward

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Proxy)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    with tempfile.TemporaryDirectory() as profile:
        done = subprocess.run(
            [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--no-first-run", "--hide-scrollbars", "--virtual-time-budget=5000",
             f"--user-data-dir={profile}", "--window-size=1100,1400", f"--screenshot={out}",
             f"http://127.0.0.1:{server.server_port}{target.path or '/'}"],
            capture_output=True, text=True, timeout=120,
        )
    server.shutdown()
    if done.returncode != 0:
        sys.exit(f"chromium failed: {done.stderr[-500:]}")


if __name__ == "__main__":
    main()
