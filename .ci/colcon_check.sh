#!/usr/bin/env bash
# Builds the package with colcon in a temporary workspace, as a full-ROS user would, and checks
# that every console script lands in install/ssarm_force_estimator/lib/ssarm_force_estimator/.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
ws=$(mktemp -d)
trap 'rm -rf "$ws"' EXIT
mkdir -p "$ws/src/ssarm_force_estimator"
(cd "$repo" && git ls-files -co --exclude-standard | tar -cf - -T - ) | tar -xf - -C "$ws/src/ssarm_force_estimator"
(cd "$ws" && colcon build --event-handlers console_direct- > "$ws/build.log" 2>&1) || {
  cat "$ws/build.log"; echo "colcon build failed"; exit 1; }
libdir="$ws/install/ssarm_force_estimator/lib/ssarm_force_estimator"
scripts=$(python3 -c "
import ast, sys
tree = ast.parse(open('$repo/setup.py').read())
for node in ast.walk(tree):
    if isinstance(node, ast.Assign) and any(getattr(t, 'id', '') == 'CONSOLE_SCRIPTS' for t in node.targets):
        for elt in node.value.elts:
            print(elt.value.split('=')[0].strip())
")
missing=0
for s in $scripts; do
  if [ -x "$libdir/$s" ]; then echo "colcon: $s installed"; else echo "colcon: $s MISSING in $libdir"; missing=1; fi
done
for f in package.xml config/ssarm3.urdf; do
  [ -f "$ws/install/ssarm_force_estimator/share/ssarm_force_estimator/$f" ] || { echo "colcon: share/$f missing"; missing=1; }
done
[ -f "$ws/install/ssarm_force_estimator/share/ament_index/resource_index/packages/ssarm_force_estimator" ] || { echo "colcon: ament index marker missing"; missing=1; }
# The installed executable runs from the install space alone (not from this checkout).
(cd "$ws" && set +u && source install/setup.bash && cd / && "$libdir/ssarm_model" > "$ws/model.txt" && grep -q "tool0 position" "$ws/model.txt") || {
  echo "colcon: installed ssarm_model does not run"; missing=1; }
exit $missing
