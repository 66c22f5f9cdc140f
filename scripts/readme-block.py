"""Replaces the text between `<!-- NAME:start -->` and `<!-- NAME:end -->` in README.md.

Usage: python3 scripts/readme-block.py NAME BODY_FILE
The body is written as is between the markers; a README without them is an error.
"""
import sys

name, body_file = sys.argv[1], sys.argv[2]
start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
readme = open("README.md").read()
if start not in readme or end not in readme:
    sys.exit(f"{name}: README.md has no {name} markers")
head, rest = readme.split(start, 1)
_, tail = rest.split(end, 1)
body = open(body_file).read().strip()
open("README.md", "w").write(f"{head}{start}\n{body}\n{end}{tail}")
print(f"README.md: {name} block updated")
