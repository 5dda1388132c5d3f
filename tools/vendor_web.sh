#!/usr/bin/env bash
# Refresh the operator console's vendored browser assets from the npm registry (versions
# pinned in package.json). The copies are committed, so `pip install` needs no npm, and the
# api stage serves them itself: the console makes no request off the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
npm install --no-audit --no-fund --ignore-scripts --no-package-lock --silent
out=atlas_cueing_services/web/vendor
rm -rf "$out" && mkdir -p "$out"
cp node_modules/three/build/three.module.js "$out/three.module.js"
cp node_modules/three/build/three.core.js "$out/three.core.js"
cp node_modules/three/examples/jsm/controls/OrbitControls.js "$out/OrbitControls.js"
cp node_modules/uplot/dist/uPlot.iife.min.js "$out/uPlot.iife.min.js"
cp node_modules/uplot/dist/uPlot.min.css "$out/uPlot.min.css"
cp node_modules/three/LICENSE "$out/LICENSE.three"
cp node_modules/uplot/LICENSE "$out/LICENSE.uplot"
node -e 'const p=require("./package.json").dependencies;for(const k in p)console.log(k+" "+require("./node_modules/"+k+"/package.json").version)' > "$out/VERSIONS"
echo "vendored into $out:"; cat "$out/VERSIONS"
