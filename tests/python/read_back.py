"""Downloads every object under a prefix of the test servers' bucket (or Hub repository) into a
directory, with the stores' own clients (boto3 for S3; the JSON API's media download, with
requests, for gcp-storage-emulator; huggingface_hub for the Hub stand-in), for tests that compare
what oxemix pushed with what it had.

usage: read_back.py s3|gcs|hf ENDPOINT PREFIX OUT_DIR
"""

import os
import sys
import urllib.parse

# These servers are on 127.0.0.1: the test environment's HF_HUB_OFFLINE is for the Hub itself.
os.environ["HF_HUB_OFFLINE"] = "0"

kind, endpoint, prefix, out = sys.argv[1:5]
prefix = prefix.strip("/") + "/"


def save(key, data):
    path = os.path.join(out, key[len(prefix):])
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)


if kind == "s3":
    import boto3

    s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test",
                      aws_secret_access_key="test", region_name="us-east-1")
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket="oxemix", Prefix=prefix):
        for o in page.get("Contents", []):
            save(o["Key"], s3.get_object(Bucket="oxemix", Key=o["Key"])["Body"].read())
elif kind == "hf":
    import tempfile
    from huggingface_hub import HfApi, hf_hub_download

    api = HfApi(endpoint=endpoint)
    cache = tempfile.mkdtemp()
    for name in api.list_repo_files("oxemix/sample", repo_type="dataset"):
        if name.startswith(prefix):
            local = hf_hub_download("oxemix/sample", name, repo_type="dataset", endpoint=endpoint,
                                    cache_dir=cache)
            save(name, open(local, "rb").read())
else:
    import requests

    token = None
    while True:
        params = {"prefix": prefix}
        if token:
            params["pageToken"] = token
        page = requests.get(f"{endpoint}/storage/v1/b/oxemix/o", params=params).json()
        for o in page.get("items", []):
            name = urllib.parse.quote(o["name"], safe="")
            r = requests.get(f"{endpoint}/storage/v1/b/oxemix/o/{name}", params={"alt": "media"})
            r.raise_for_status()
            save(o["name"], r.content)
        token = page.get("nextPageToken")
        if not token:
            break
