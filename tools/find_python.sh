#!/usr/bin/env bash
# Print the path of a working Python 3.12 interpreter (the Mitsuba/Dr.Jit wheels used are cp312).
for c in python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12 $(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python3.12 2>/dev/null | sort -V -r); do
  if "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then
    command -v "$c"; exit 0
  fi
done
exit 1
