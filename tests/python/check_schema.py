"""Checks JSON documents against one of oxemix's documented schemas (docs/schemas/).

Usage: check_schema.py SCHEMA_FILE < DOCUMENTS

DOCUMENTS is one JSON document, or JSON Lines (one document a line). Each is validated with
the `jsonschema` package's Draft 2020-12 validator, after the schema itself is checked against
the meta-schema. Exits 1 naming each document and error that does not validate.
"""

import json
import sys

import jsonschema


def documents(text):
    try:
        return [json.loads(text)]
    except json.JSONDecodeError:
        return [json.loads(line) for line in text.splitlines() if line.strip()]


def main():
    with open(sys.argv[1]) as f:
        schema = json.load(f)
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    docs = documents(sys.stdin.read())
    if not docs:
        print(f"{sys.argv[1]}: no document to check", file=sys.stderr)
        return 1
    bad = 0
    for i, doc in enumerate(docs):
        for e in validator.iter_errors(doc):
            bad += 1
            where = "/".join(str(p) for p in e.absolute_path) or "(top)"
            print(f"document {i}, at {where}: {e.message}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
