"""Uploads a folder to the Hub stand-in with the real huggingface_hub client (`upload_folder`,
LFS transfers: HF_HUB_DISABLE_XET=1), so a test can compare what oxemix's push made of the same
folder with what huggingface_hub makes of it on the same server.

usage: hub_upload.py ENDPOINT FOLDER PATH_IN_REPO
"""

import os
import sys

os.environ["HF_HUB_DISABLE_XET"] = "1"
# The stand-in is on 127.0.0.1: the test environment's HF_HUB_OFFLINE is for the Hub itself.
os.environ["HF_HUB_OFFLINE"] = "0"

from huggingface_hub import HfApi  # noqa: E402

endpoint, folder, path_in_repo = sys.argv[1:4]
api = HfApi(endpoint=endpoint, token="hf_test")
api.upload_folder(repo_id="oxemix/sample", repo_type="dataset", folder_path=folder,
                  path_in_repo=path_in_repo, ignore_patterns=[".oxemix/*"])
