"""Object-store servers for oxemix's remote-source tests, started by the tests themselves.

    python object_servers.py KIND --upload DIR=PREFIX [--upload ...] [--fault SPEC ...] --log FILE
    python object_servers.py KIND --upload DIR=PREFIX --direct      (no proxy: benchmarks)

KIND is one of:
  s3   moto's S3 server (moto.server.ThreadedMotoServer), bucket "oxemix"
  gcs  gcp-storage-emulator, bucket "oxemix"
  hf   a stand-in for the Hugging Face Hub's dataset routes (/api/datasets/R/tree/REV/PATH and
       /datasets/R/resolve/REV/PATH, with Range, ETag, X-Repo-Commit and, for LFS files,
       X-Linked-Etag and X-Linked-Size), repository "oxemix/sample"; an upload's PREFIX may end
       in @REVISION (default main)
  http the uploaded files under plain http (read by name only)

The server runs behind a proxy on 127.0.0.1 that counts the body bytes of every response in
FILE (one JSON line per request: method, path, status, bytes) and injects faults:
  status:SUBSTR:CODE:K   the first K requests whose path contains SUBSTR get HTTP CODE
  reset:SUBSTR:N:K       the first K responses to such requests are cut after N body bytes
  corrupt:SUBSTR:K       the first K such responses have one body byte flipped (K=0: all)
  slow:SUBSTR:RATE       every such response's body is sent at RATE bytes a second (a
                         download a test can kill in the middle)
  drop:SUBSTR:K          the first K such requests are read whole and their connection closed
                         with no answer (an upload whose connection dropped)
  delay:SUBSTR:MS        every such request waits MS milliseconds before it is answered (an
                         upload a test can kill in the middle)
and, as a hostile store would:
  link:SUBSTR:TARGET     every such response names a next page in a `Link: <URL>; rel="next"`
                         header: TARGET "self" is the request's own URL, "other" the same path
                         at http://localhost:PORT (another origin)
  pagetoken:SUBSTR       every such JSON response gets "nextPageToken": "again"
  endless:SUBSTR         every such GET is answered 200 with a body that never ends
  bigsize:SUBSTR         every such JSON listing (a list of entries) lists each as 10 TB
  nulkey:SUBSTR          every such JSON listing gets one more file, its path holding a NUL
Each log line also says whether the request carried an Authorization header ("auth") and the
Host it was sent to ("host").
It prints one JSON line, {"endpoint": "http://127.0.0.1:PORT"}, once everything is uploaded,
and serves until stdin closes.
"""

import argparse
import base64
import hashlib
import http.client
import http.server
import json
import os
import socket
import socketserver
import sys
import threading
import time
import urllib.parse

BUCKET = "oxemix"
REPO = "oxemix/sample"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def files_of(uploads):
    """(local path, key, revision) of every file to upload."""
    out = []
    for spec in uploads:
        local, _, prefix = spec.partition("=")
        prefix, _, rev = prefix.partition("@")
        rev = rev or "main"
        for root, _, names in os.walk(local):
            for n in sorted(names):
                path = os.path.join(root, n)
                rel = os.path.relpath(path, local).replace(os.sep, "/")
                key = f"{prefix.strip('/')}/{rel}" if prefix.strip("/") else rel
                out.append((path, key, rev))
    return out


def start_s3(files):
    from moto.server import ThreadedMotoServer
    import boto3

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    s3 = boto3.client(
        "s3",
        endpoint_url=f"http://127.0.0.1:{port}",
        aws_access_key_id="test",
        aws_secret_access_key="test",
        region_name="us-east-1",
    )
    s3.create_bucket(Bucket=BUCKET)
    for path, key, _ in files:
        with open(path, "rb") as f:
            s3.put_object(Bucket=BUCKET, Key=key, Body=f.read())
    return port


def start_gcs(files):
    from gcp_storage_emulator.server import create_server
    import requests

    port = free_port()
    server = create_server("127.0.0.1", port, in_memory=True, default_bucket=BUCKET)
    server.start()
    base = f"http://127.0.0.1:{port}"
    for path, key, _ in files:
        with open(path, "rb") as f:
            r = requests.post(
                f"{base}/upload/storage/v1/b/{BUCKET}/o",
                params={"uploadType": "media", "name": key},
                data=f.read(),
                headers={"Content-Type": "application/octet-stream"},
            )
            r.raise_for_status()
    return port


def git_blob_sha1(data):
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def is_lfs(key):
    """Files the Hub keeps in LFS (binary data), the rest in git, as a repository's
    .gitattributes usually says."""
    return key.endswith((".parquet", ".mp4", ".tfrecord", ".mcap", ".safetensors")) or ".tfrecord-" in key


def start_hf_or_http(files, kind):
    # revision -> key -> bytes
    revs = {}
    for path, key, rev in files:
        with open(path, "rb") as f:
            revs.setdefault(rev, {})[key] = f.read()
    if kind == "hf":
        revs.setdefault("main", {})
    commits = {rev: hashlib.sha1(rev.encode()).hexdigest() for rev in revs}

    lfs = {}       # oid -> bytes, uploaded and checked
    parts = {}     # oid -> {part number: bytes}
    write_lock = threading.Lock()

    class Hub(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def json_body(self):
            n = int(self.headers.get("Content-Length") or 0)
            return self.rfile.read(n) if n else b""

        def reply(self, status, value, headers=()):
            self.send_body(status, json.dumps(value).encode(), [("Content-Type", "application/json"), *headers])

        def base(self):
            return f"http://{self.headers.get('Host')}"

        def do_PUT(self):
            path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
            data = self.json_body()
            if kind != "hf" or not path.startswith("/lfs-upload/"):
                return self.not_found()
            rest = path[len("/lfs-upload/"):].split("/")
            oid = rest[0]
            with write_lock:
                if len(rest) == 3 and rest[1] == "part":
                    parts.setdefault(oid, {})[int(rest[2])] = data
                    return self.send_body(200, b"", [("ETag", f'"{hashlib.md5(data).hexdigest()}"')])
                if hashlib.sha256(data).hexdigest() != oid:
                    return self.reply(400, {"error": "the content's sha256 is not the oid"})
                lfs[oid] = data
            return self.send_body(200, b"")

        def do_POST(self):
            url = urllib.parse.urlsplit(self.path)
            path = urllib.parse.unquote(url.path)
            data = self.json_body()
            if kind != "hf":
                return self.not_found()
            if path == "/api/repos/create":
                v = json.loads(data)
                repo = f"{v.get('organization') or ''}/{v['name']}".lstrip("/")
                if repo == REPO:
                    return self.reply(409, {"error": "You already created this dataset repo", "url": f"{self.base()}/datasets/{REPO}"})
                return self.reply(403, {"error": "this stand-in holds one repository, " + REPO})
            pre = f"/api/datasets/{REPO}/preupload/"
            if path.startswith(pre):
                rev = path[len(pre):]
                have = revs.get(rev, {})
                files = []
                for f in json.loads(data)["files"]:
                    # As the Hub decides: binary data (by the repository's .gitattributes) and
                    # anything over 10 MB goes to LFS.
                    mode = "lfs" if is_lfs(f["path"]) or f["size"] > 10_000_000 else "regular"
                    old = have.get(f["path"])
                    files.append({"path": f["path"], "uploadMode": mode, "shouldIgnore": False,
                                  "oid": git_blob_sha1(old) if old is not None else None})
                return self.reply(200, {"files": files, "commitOid": commits.get(rev)})
            if path == f"/datasets/{REPO}.git/info/lfs/objects/batch":
                v = json.loads(data)
                out, multipart = [], False
                for o in v["objects"]:
                    entry = {"oid": o["oid"], "size": o["size"], "authenticated": True}
                    if o["oid"] not in lfs:
                        href = f"{self.base()}/lfs-upload/{o['oid']}"
                        header = {}
                        if o["size"] > 5 << 20 and "multipart" in v.get("transfers", []):
                            chunk = 5 << 20
                            n = (o["size"] + chunk - 1) // chunk
                            header = {"chunk_size": str(chunk),
                                      **{str(i): f"{href}/part/{i}" for i in range(1, n + 1)}}
                            multipart = True
                        entry["actions"] = {"upload": {"href": href, "header": header},
                                            "verify": {"href": f"{self.base()}/lfs-verify"}}
                    out.append(entry)
                return self.reply(200, {"transfer": "multipart" if multipart else "basic", "objects": out})
            if path.startswith("/lfs-upload/"):
                # A multipart upload's completion: the parts joined in order.
                oid = path[len("/lfs-upload/"):]
                v = json.loads(data)
                with write_lock:
                    got = parts.pop(oid, {})
                    joined = b"".join(got[p["partNumber"]] for p in sorted(v["parts"], key=lambda p: p["partNumber"]))
                    if hashlib.sha256(joined).hexdigest() != oid:
                        return self.reply(400, {"error": "the parts do not make the oid"})
                    lfs[oid] = joined
                return self.reply(200, {})
            if path == "/lfs-verify":
                v = json.loads(data)
                ok = v["oid"] in lfs and len(lfs[v["oid"]]) == v["size"]
                return self.reply(200 if ok else 404, {} if ok else {"error": "not uploaded"})
            commit = f"/api/datasets/{REPO}/commit/"
            if path.startswith(commit):
                rev = path[len(commit):]
                lines = [json.loads(l) for l in data.splitlines() if l.strip()]
                if not lines or lines[0].get("key") != "header":
                    return self.reply(400, {"error": "the commit has no header"})
                changes = {}
                for l in lines[1:]:
                    k, v = l["key"], l["value"]
                    if k == "file":
                        changes[v["path"]] = base64.b64decode(v["content"])
                    elif k == "lfsFile":
                        if v["oid"] not in lfs or len(lfs[v["oid"]]) != v["size"]:
                            return self.reply(422, {"error": f"LFS object {v['oid']} of {v['path']} was not uploaded"})
                        changes[v["path"]] = lfs[v["oid"]]
                    elif k == "deletedFile":
                        changes[v["path"]] = None
                    else:
                        return self.reply(400, {"error": f"unknown line {k}"})
                with write_lock:
                    tree = revs.setdefault(rev, {})
                    for key, value in changes.items():
                        if value is None:
                            tree.pop(key, None)
                        else:
                            tree[key] = value
                    sha = hashlib.sha1((commits.get(rev, "") + json.dumps(sorted(changes))).encode()).hexdigest()
                    commits[rev] = sha
                return self.reply(200, {"commitOid": sha, "commitUrl": f"{self.base()}/datasets/{REPO}/commit/{sha}",
                                        "success": True})
            return self.not_found()

        def log_message(self, *a):
            pass

        def send_body(self, status, body, headers=()):
            self.send_response(status)
            for k, v in headers:
                self.send_header(k, v)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def not_found(self):
            self.send_body(404, b'{"error": "not found"}', [("X-Error-Code", "EntryNotFound")])

        def do_HEAD(self):
            self.do_GET()

        def do_GET(self):
            url = urllib.parse.urlsplit(self.path)
            path = urllib.parse.unquote(url.path)
            if kind == "http":
                return self.serve_file(revs.get("main", {}), path.lstrip("/"), "main")
            tree = f"/api/datasets/{REPO}/tree/"
            resolve = f"/datasets/{REPO}/resolve/"
            if path.startswith(tree):
                rev, _, prefix = path[len(tree):].partition("/")
                rev = urllib.parse.unquote(rev)
                if rev not in revs:
                    return self.not_found()
                prefix = prefix.strip("/")
                recursive = "recursive=true" in (url.query or "")
                entries, dirs = [], set()
                for key in sorted(revs[rev]):
                    if prefix and not key.startswith(prefix + "/"):
                        continue
                    rest = key[len(prefix) + 1:] if prefix else key
                    if not recursive and "/" in rest:
                        dirs.add((prefix + "/" if prefix else "") + rest.split("/")[0])
                        continue
                    data = revs[rev][key]
                    e = {"type": "file", "oid": git_blob_sha1(data), "size": len(data), "path": key}
                    if is_lfs(key):
                        e["lfs"] = {"oid": hashlib.sha256(data).hexdigest(), "size": len(data), "pointerSize": 134}
                    entries.append(e)
                entries = [{"type": "directory", "oid": "0" * 40, "size": 0, "path": d} for d in sorted(dirs)] + entries
                if not entries:
                    return self.not_found()
                return self.send_body(200, json.dumps(entries).encode(), [("Content-Type", "application/json")])
            if path.startswith(resolve):
                rev, _, key = path[len(resolve):].partition("/")
                rev = urllib.parse.unquote(rev)
                rev = next((r for r, c in commits.items() if c == rev), rev)
                return self.serve_file(revs.get(rev, {}), key, rev)
            return self.not_found()

        def serve_file(self, files, key, rev):
            if key not in files:
                return self.not_found()
            data = files[key]
            headers = [("Accept-Ranges", "bytes"), ("Content-Type", "application/octet-stream")]
            if kind == "hf":
                headers.append(("X-Repo-Commit", commits[rev]))
                if is_lfs(key):
                    sha = hashlib.sha256(data).hexdigest()
                    headers += [("ETag", f'"{sha}"'), ("X-Linked-Etag", f'"{sha}"'), ("X-Linked-Size", str(len(data)))]
                else:
                    headers.append(("ETag", f'"{git_blob_sha1(data)}"'))
            else:
                headers.append(("ETag", f'"{hashlib.md5(data).hexdigest()}"'))
            rng = self.headers.get("Range")
            if rng and rng.startswith("bytes="):
                a, _, b = rng[6:].partition("-")
                a = int(a) if a else 0
                b = int(b) if b else len(data) - 1
                b = min(b, len(data) - 1)
                headers.append(("Content-Range", f"bytes {a}-{b}/{len(data)}"))
                return self.send_body(206, data[a:b + 1], headers)
            return self.send_body(200, data, headers)

    port = free_port()
    server = socketserver.ThreadingTCPServer(("127.0.0.1", port), Hub)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return port


class Faults:
    def __init__(self, specs):
        self.lock = threading.Lock()
        self.rules = []
        for s in specs:
            parts = s.split(":")
            kind = parts[0]
            if kind == "status":
                self.rules.append({"kind": kind, "sub": parts[1], "code": int(parts[2]), "left": int(parts[3])})
            elif kind == "reset":
                self.rules.append({"kind": kind, "sub": parts[1], "after": int(parts[2]), "left": int(parts[3])})
            elif kind == "corrupt":
                k = int(parts[2])
                self.rules.append({"kind": kind, "sub": parts[1], "left": k if k > 0 else -1})
            elif kind == "drop":
                self.rules.append({"kind": kind, "sub": parts[1], "left": int(parts[2])})
            elif kind == "delay":
                self.rules.append({"kind": kind, "sub": parts[1], "ms": int(parts[2]), "left": -1})
            elif kind == "slow":
                self.rules.append({"kind": kind, "sub": parts[1], "rate": int(parts[2]), "left": -1})
            elif kind == "link":
                self.rules.append({"kind": kind, "sub": parts[1], "target": parts[2], "left": -1})
            elif kind in ("pagetoken", "endless", "bigsize", "nulkey"):
                self.rules.append({"kind": kind, "sub": parts[1], "left": -1})
            else:
                raise SystemExit(f"unknown fault {s}")

    def take(self, kind, path):
        with self.lock:
            for r in self.rules:
                if r["kind"] == kind and r["sub"] in path and r["left"] != 0:
                    r["left"] -= 1
                    return r
        return None


def start_proxy(upstream_port, faults, log_path):
    log_lock = threading.Lock()

    def log(entry, handler):
        entry["auth"] = handler.headers.get("Authorization") is not None
        entry["host"] = handler.headers.get("Host", "")
        with log_lock, open(log_path, "a") as f:
            f.write(json.dumps(entry) + "\n")

    class Proxy(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *a):
            pass

        def read_body(self):
            if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                out = b""
                while True:
                    size = int(self.rfile.readline().split(b";")[0].strip() or b"0", 16)
                    if size == 0:
                        while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                            pass
                        return out
                    out += self.rfile.read(size)
                    self.rfile.readline()
            n = int(self.headers.get("Content-Length") or 0)
            return self.rfile.read(n) if n else None

        def handle_any(self):
            body = self.read_body()
            delay = faults.take("delay", self.path)
            if delay:
                time.sleep(delay["ms"] / 1000)
            if faults.take("drop", self.path):
                log({"method": self.command, "path": self.path, "status": 0, "bytes": 0, "fault": "drop"}, self)
                self.close_connection = True
                try:
                    self.connection.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                return
            status_fault = faults.take("status", self.path)
            if status_fault:
                msg = b"injected fault"
                self.send_response(status_fault["code"])
                self.send_header("Content-Length", str(len(msg)))
                self.end_headers()
                self.wfile.write(msg)
                log({"method": self.command, "path": self.path, "status": status_fault["code"], "bytes": 0, "fault": "status"}, self)
                return
            if self.command == "GET" and faults.take("endless", self.path):
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Connection", "close")
                self.end_headers()
                self.close_connection = True
                written = 0
                try:
                    self.wfile.write(b"[")
                    while True:
                        self.wfile.write(b" " * 65536)
                        written += 65536
                except OSError:
                    pass
                log({"method": self.command, "path": self.path, "status": 200,
                     "bytes": written, "fault": "endless"}, self)
                return
            conn = http.client.HTTPConnection("127.0.0.1", upstream_port, timeout=60)
            headers = {k: v for k, v in self.headers.items()
                       if k.lower() not in ("connection", "transfer-encoding", "content-length")}
            if body is not None:
                headers["Content-Length"] = str(len(body))
            conn.request(self.command, self.path, body=body, headers=headers)
            resp = conn.getresponse()
            data = resp.read()
            conn.close()
            fault = None
            if self.command == "GET" and resp.status in (200, 206) and data:
                reset = faults.take("reset", self.path)
                corrupt = None if reset else faults.take("corrupt", self.path)
                if corrupt:
                    i = len(data) // 2
                    data = data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
                    fault = "corrupt"
                if reset:
                    fault = "reset"
            if self.command == "GET" and resp.status == 200 and faults.take("pagetoken", self.path):
                try:
                    page = json.loads(data)
                    page["nextPageToken"] = "again"
                    data = json.dumps(page).encode()
                    fault = "pagetoken"
                except (ValueError, TypeError):
                    pass
            if self.command == "GET" and resp.status == 200 and faults.take("bigsize", self.path):
                try:
                    entries = json.loads(data)
                    for e in entries:
                        if e.get("type") == "file":
                            e["size"] = 10 ** 13
                            if "lfs" in e:
                                e["lfs"]["size"] = 10 ** 13
                    data = json.dumps(entries).encode()
                    fault = "bigsize"
                except (ValueError, TypeError, AttributeError):
                    pass
            if self.command == "GET" and resp.status == 200 and faults.take("nulkey", self.path):
                try:
                    entries = json.loads(data)
                    files = [e for e in entries if e.get("type") == "file"]
                    if files:
                        head = files[0]["path"].rsplit("/", 1)[0]
                        entries.append({"type": "file", "oid": "0" * 40, "size": 1,
                                        "path": head + "/bad\u0000name"})
                        data = json.dumps(entries).encode()
                        fault = "nulkey"
                except (ValueError, TypeError, AttributeError):
                    pass
            link = faults.take("link", self.path)
            self.send_response(resp.status)
            if link:
                here = self.server.server_address[1]
                host = "127.0.0.1" if link["target"] == "self" else "localhost"
                self.send_header("Link", f'<http://{host}:{here}{self.path}>; rel="next"')
                fault = "link"
            for k, v in resp.getheaders():
                if k.lower() not in ("transfer-encoding", "connection", "content-length", "server", "date"):
                    self.send_header(k, v)
            if self.command == "HEAD":
                # A HEAD answer says the length of the body a GET would have.
                self.send_header("Content-Length", resp.getheader("Content-Length") or "0")
            else:
                self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            sent = data
            if fault == "reset":
                sent = data[: reset["after"]]
            slow = faults.take("slow", self.path) if self.command == "GET" else None
            written = 0
            if self.command != "HEAD" and slow:
                # Sent a piece at a time: a client that stops reading and hangs up is seen
                # (the bytes logged are those it was sent before).
                step = 4096
                try:
                    for i in range(0, len(sent), step):
                        self.wfile.write(sent[i:i + step])
                        self.wfile.flush()
                        written += len(sent[i:i + step])
                        time.sleep(step / slow["rate"])
                except OSError:
                    fault = "client-closed"
                    self.close_connection = True
            elif self.command != "HEAD":
                self.wfile.write(sent)
                written = len(sent)
            log({"method": self.command, "path": self.path, "status": resp.status,
                 "bytes": written, "fault": fault}, self)
            if fault == "client-closed":
                return
            if fault == "reset":
                self.wfile.flush()
                self.connection.shutdown(socket.SHUT_RDWR)
                self.close_connection = True

        do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = handle_any

    port = free_port()
    server = socketserver.ThreadingTCPServer(("127.0.0.1", port), Proxy)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return port


def main():
    import logging
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    ap = argparse.ArgumentParser()
    ap.add_argument("kind", choices=["s3", "gcs", "hf", "http"])
    ap.add_argument("--upload", action="append", default=[])
    ap.add_argument("--fault", action="append", default=[])
    ap.add_argument("--log")
    ap.add_argument("--direct", action="store_true",
                    help="no proxy: the server's own endpoint (benchmarks; nothing logged)")
    args = ap.parse_args()
    if not args.direct and not args.log:
        ap.error("--log is needed unless --direct")
    files = files_of(args.upload)
    if args.kind == "s3":
        port = start_s3(files)
    elif args.kind == "gcs":
        port = start_gcs(files)
    else:
        port = start_hf_or_http(files, args.kind)
    if not args.direct:
        port = start_proxy(port, Faults(args.fault), args.log)
    print(json.dumps({"endpoint": f"http://127.0.0.1:{port}"}), flush=True)
    sys.stdin.read()


if __name__ == "__main__":
    main()
