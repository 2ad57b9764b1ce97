#!/usr/bin/env python3
"""Serve a static folder, open a page in headless Chromium, await one JS expression.

Usage:
  python3 tests/web/drive.py --root DIR [--page index.html] --eval 'JS EXPRESSION'
      [--timeout 300] [--chromium PATH] [--chromium-arg ARG]... [--no-webgpu] [--keep-profile]

Prints {"value": ..., "console": [...], "seconds": ...} on success (exit 0);
on failure prints the reason, the page console and Chromium's log tail to stderr
(exit 1). Standard library only: Chromium is driven over the DevTools protocol
through --remote-debugging-pipe (fd 3 in, fd 4 out, NUL-terminated JSON).
"""
import argparse, fcntl, functools, json, os, shutil, signal, subprocess, sys
import tempfile, threading, time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

VERBOSE = os.environ.get("DUET_DRIVE_VERBOSE") == "1"


class DriveError(Exception):
    pass


class Handler(SimpleHTTPRequestHandler):
    extensions_map = {**SimpleHTTPRequestHandler.extensions_map,
                      ".wasm": "application/wasm", ".js": "text/javascript",
                      ".mjs": "text/javascript", ".json": "application/json",
                      ".safetensors": "application/octet-stream"}

    def send_head(self):
        # Chromium always asks for a favicon; a 404 line in every console is noise.
        if self.path == "/favicon.ico" and not os.path.exists(self.translate_path(self.path)):
            self.send_response(204)
            self.end_headers()
            return None
        return super().send_head()

    def end_headers(self):
        # Rebuilt artifacts must never be served stale from Chromium's cache.
        self.send_header("Cache-Control", "no-store")
        super().end_headers()

    def log_message(self, fmt, *args):
        if VERBOSE:
            super().log_message(fmt, *args)


class Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address):
        # Chromium dropping connections on shutdown is not worth a traceback.
        if VERBOSE:
            super().handle_error(request, client_address)


def describe(obj):
    """One RemoteObject as console text."""
    if "value" in obj:
        v = obj["value"]
        return v if isinstance(v, str) else json.dumps(v)
    if "preview" in obj:  # objects arrive by reference; show Chromium's shallow preview
        pv, arr = obj["preview"], obj.get("subtype") == "array"
        items = [(p.get("value", p["type"]) if arr else f"{p['name']}: {p.get('value', p['type'])}")
                 for p in pv.get("properties", [])] + (["…"] if pv.get("overflow") else [])
        return f"{obj.get('description', '')} {'[' if arr else '{'}{', '.join(items)}{']' if arr else '}'}"
    return str(obj.get("unserializableValue") or obj.get("description") or obj.get("type"))


class Browser:
    """Chromium on the other end of --remote-debugging-pipe, plus what its page logged."""

    def __init__(self, exe, scratch, log, extra_args, no_webgpu, deadline):
        to_child_r, self.out_fd = os.pipe()
        self.in_fd, from_child_w = os.pipe()

        def wire_fds():
            # Move both ends above 4 first so the dup2s can't clobber each other.
            r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)
            w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
            os.dup2(r, 3)
            os.dup2(w, 4)

        # Killed, Chromium leaves its /tmp/org.chromium.* dirs behind: keep them in scratch.
        env = {**os.environ, "TMPDIR": os.path.join(scratch, "tmp")}
        os.mkdir(env["TMPDIR"])
        webgpu = ["--disable-webgpu"] if no_webgpu else ["--enable-unsafe-webgpu"]
        cmd = [exe, "--headless=new", "--no-sandbox",
               f"--user-data-dir={os.path.join(scratch, 'profile')}",
               *webgpu, "--enable-logging=stderr",
               "--remote-debugging-pipe", "--no-first-run", "--no-default-browser-check",
               "--disable-gpu-sandbox", *extra_args, "about:blank"]
        # Own process group, so cleanup reaches the GPU/renderer children too
        # and a terminal Ctrl-C reaches only us.
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                     env=env, pass_fds=(3, 4), preexec_fn=wire_fds,
                                     start_new_session=True)
        # Drop our copies of the child's ends, or EOF never arrives when it dies.
        os.close(to_child_r)
        os.close(from_child_w)
        self.deadline, self.cond = deadline, threading.Condition()
        self.replies, self.next_id, self.closed = {}, 0, False
        self.console, self.session, self.loaded = [], None, False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        partial = []  # pieces of a message not yet terminated; big results span many reads
        try:
            while chunk := os.read(self.in_fd, 1 << 20):
                *ends, rest = chunk.split(b"\0")
                for end in ends:
                    self._dispatch(json.loads(b"".join(partial) + end))
                    partial = []
                partial.append(rest)
        finally:  # EOF (or garbage) means nobody will answer: wake all waiters
            with self.cond:
                self.closed = True
                self.cond.notify_all()

    def _dispatch(self, msg):
        method, p = msg.get("method"), msg.get("params", {})
        if "id" in msg:
            with self.cond:
                self.replies[msg["id"]] = msg
                self.cond.notify_all()
        elif method == "Runtime.consoleAPICalled":
            self.console.append(f"[{p['type']}] " + " ".join(describe(a) for a in p.get("args", [])))
        elif method == "Runtime.exceptionThrown":
            d = p["exceptionDetails"]
            self.console.append(f"[exception] {d.get('text', '')} "
                                f"{d.get('exception', {}).get('description', '')}".rstrip())
        elif method == "Log.entryAdded":
            e = p["entry"]
            where = f" ({e['url']})" if e.get("url") else ""
            self.console.append(f"[{e['level']}:{e['source']}] {e['text']}{where}")
        elif method == "Page.loadEventFired" and msg.get("sessionId") == self.session:
            with self.cond:
                self.loaded = True
                self.cond.notify_all()

    def wait_for(self, ready, what):
        """Block until ready() (checked under the lock), Chromium's exit, or the deadline."""
        with self.cond:
            while not ready():
                left = self.deadline - time.monotonic()
                if self.closed:
                    try:
                        code = self.proc.wait(2)
                    except subprocess.TimeoutExpired:
                        code = "none yet"
                    raise DriveError(f"{what}: chromium closed the pipe (exit code {code})")
                if left <= 0:
                    raise DriveError(f"timed out waiting for {what}")
                self.cond.wait(left)

    def send(self, method, params=None, session=None):
        with self.cond:
            self.next_id += 1
            mid = self.next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        try:
            os.write(self.out_fd, json.dumps(msg).encode() + b"\0")
        except BrokenPipeError:
            pass  # Chromium is gone; wait_for reports it with the exit code
        self.wait_for(lambda: mid in self.replies, method)
        reply = self.replies.pop(mid)
        if "error" in reply:
            raise DriveError(f"{method} failed: {reply['error']}")
        return reply.get("result", {})

    def close(self):
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
        # SIGKILL a stuck browser and any child outliving it (PID 1 reaps the zombies).
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()
        os.close(self.out_fd)


def run(b, url, expression):
    target = b.send("Target.createTarget", {"url": "about:blank"})["targetId"]
    s = b.session = b.send("Target.attachToTarget",
                           {"targetId": target, "flatten": True})["sessionId"]
    for domain in ("Runtime", "Page", "Log"):
        b.send(f"{domain}.enable", session=s)
    with b.cond:
        b.loaded = False  # only the load of our page counts, not about:blank's
    nav = b.send("Page.navigate", {"url": url}, session=s)
    if nav.get("errorText"):
        raise DriveError(f"navigating to {url}: {nav['errorText']}")
    b.wait_for(lambda: b.loaded, f"the load event of {url}")
    start = time.monotonic()
    res = b.send("Runtime.evaluate", {"expression": expression, "awaitPromise": True,
                                      "returnByValue": True}, session=s)
    seconds = round(time.monotonic() - start, 3)
    if "exceptionDetails" in res:
        d = res["exceptionDetails"]
        exc = d.get("exception", {})
        raise DriveError("the expression threw: "
                         + (exc.get("description") or describe(exc) if exc else d.get("text", "")))
    r = res["result"]
    return {"value": r.get("value", r.get("unserializableValue")), "console": list(b.console),
            "seconds": seconds}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", required=True, help="folder to serve")
    ap.add_argument("--page", default="index.html", help="page to open, relative to --root")
    ap.add_argument("--eval", required=True, dest="expression", help="JS expression to await")
    ap.add_argument("--timeout", type=float, default=300, help="seconds for the whole run")
    ap.add_argument("--chromium", default="chromium", help="browser executable")
    ap.add_argument("--chromium-arg", action="append", default=[], metavar="ARG",
                    help="extra browser flag (repeatable), e.g. --enable-features=Vulkan")
    ap.add_argument("--no-webgpu", action="store_true",
                    help="a browser without WebGPU (what the page says then)")
    ap.add_argument("--keep-profile", action="store_true",
                    help="keep the temp profile (and Chromium's TMPDIR) for inspection")
    args = ap.parse_args()
    deadline = time.monotonic() + args.timeout
    if not os.path.isdir(args.root):
        sys.exit(f"drive.py: --root {args.root!r} is not a directory")
    page = args.page.lstrip("/")
    if not os.path.isfile(os.path.join(args.root, page.split("?")[0].split("#")[0])):
        sys.exit(f"drive.py: no page {page!r} in {args.root!r}")  # else we'd probe a 404 page
    exe = shutil.which(args.chromium)
    if not exe:
        sys.exit(f"drive.py: {args.chromium!r} not found; scripts/setup.sh installs Debian's chromium")
    # SIGTERM should clean up just like Ctrl-C does (sys.exit runs the finally below).
    def on_sigterm(*_):
        print("drive.py: terminated", file=sys.stderr)
        sys.exit(143)
    signal.signal(signal.SIGTERM, on_sigterm)

    scratch = tempfile.mkdtemp(prefix="duet-chromium-")
    log = tempfile.TemporaryFile()
    browser = server = None
    try:
        # Launch before starting any thread: preexec_fn is only safe single-threaded.
        browser = Browser(exe, scratch, log, args.chromium_arg, args.no_webgpu, deadline)
        server = Server(("127.0.0.1", 0),
                        functools.partial(Handler, directory=os.path.abspath(args.root)))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        url = f"http://127.0.0.1:{server.server_address[1]}/{page}"
        print(json.dumps(run(browser, url, args.expression)))
        return 0
    except (DriveError, OSError, KeyboardInterrupt) as e:
        print(f"drive.py: {'interrupted' if isinstance(e, KeyboardInterrupt) else e}",
              file=sys.stderr)
        if browser:
            print(f"--- page console ({len(browser.console)} lines) ---", file=sys.stderr)
            print("\n".join(browser.console), file=sys.stderr)
        log.seek(0)
        # Headless Chromium in a container logs dozens of harmless D-Bus failures; skip them.
        lines = log.read().decode(errors="replace").splitlines()
        tail = [l for l in lines if "dbus" not in l.lower() and "d-bus" not in l.lower()][-60:]
        print("--- chromium stderr (tail) ---", *tail, sep="\n", file=sys.stderr)
        return 130 if isinstance(e, KeyboardInterrupt) else 1
    finally:
        if browser:
            browser.close()
        if server:
            server.shutdown()
        if args.keep_profile:
            print(f"drive.py: profile kept in {scratch}/profile", file=sys.stderr)
        else:
            for _ in range(3):  # a child killed mid-write may recreate a file once
                shutil.rmtree(scratch, ignore_errors=True)
                if not os.path.exists(scratch):
                    break
                time.sleep(0.5)


if __name__ == "__main__":
    sys.exit(main())
