#!/bin/sh
# Steps of the image build (docker/Dockerfile), kept here because the classic builder has no heredocs.
#   install.sh deps PYPROJECT [EXTRA [EXCLUDE]]   pinned requirements of the package (or of one extra,
#                                                 less the comma-separated EXCLUDE names)
#   install.sh nodeps PYPROJECT EXTRA   the extra's packages that install without their dependencies
#   install.sh self SRC                 the cobotguard package itself, no dependencies
#   install.sh stage DIR                copy the installed package's files (its RECORD) under DIR, same paths
#   install.sh slim                     drop what a runtime never reads (headers, tests, pip caches)
set -eu
if ls /wheels/*.whl >/dev/null 2>&1; then
  # The wheelhouse must be complete: a missing wheel fails here rather than half-installing from PyPI.
  index="--no-index --find-links /wheels"
else
  index=""
fi
case "$1" in
  deps)
    if [ -n "${3:-}" ]; then
      # Only the extra's own lines: the base dependencies are already in.
      python3 /docker/requirements.py "$2" "$3" --exclude "${4:-}" | sort > /tmp/all.txt
      python3 /docker/requirements.py "$2" | sort > /tmp/base.txt
      comm -23 /tmp/all.txt /tmp/base.txt > /tmp/req.txt
    else
      python3 /docker/requirements.py "$2" > /tmp/req.txt
    fi
    # shellcheck disable=SC2086
    pip install -q $index -r /tmp/req.txt
    ;;
  nodeps)
    reqs=$(python3 /docker/requirements.py "$2" "$3" --no-deps)
    # shellcheck disable=SC2086
    [ -z "$reqs" ] || pip install -q $index --no-deps $reqs
    ;;
  self)
    # Build isolation would fetch setuptools again: use the wheelhouse/PyPI one once, explicitly.
    # shellcheck disable=SC2086
    pip install -q $index "setuptools>=68" wheel
    pip install -q --no-deps --no-build-isolation "$2"
    ;;
  stage)
    site=$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    record=$(ls "$site"/cobotguard-*.dist-info/RECORD)
    cut -d, -f1 "$record" | while read -r f; do
      path=$(realpath -m "$site/$f")
      mkdir -p "$2$(dirname "$path")"
      cp -a "$path" "$2$path"
    done
    ;;
  slim)
    site=$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    # Pinocchio's cmeel prefix ships C++ headers (~200 MB) only needed to compile against it.
    rm -rf "$site/cmeel.prefix/include" "$site/cmeel.prefix/share/doc"
    rm -rf "$site"/numpy/tests "$site"/numpy/*/tests
    ;;
  *) echo "install.sh: unknown step $1" >&2; exit 2 ;;
esac
