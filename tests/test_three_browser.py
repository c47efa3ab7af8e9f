"""The three.js client in a real browser: headless Chromium (SwiftShader) renders white Lambert quads lit only
by a grid that ``export-three`` wrote and ``loadSHProbeGrid`` loaded, and reads back linear float pixels.

Truth: ``ProbeVolume.irradiance`` of the source volume (bands 0-2, as three.js holds) evaluated where
three.js samples, half a cell along the normal, divided by pi for a white Lambert surface. Within 2%.
Needs Debian's chromium and ``npm ci`` in clients/three (scripts/setup_browser.sh); skipped without them
unless CI is set, where it fails instead.
"""

import json
import math
import os

import numpy as np
import pytest

from headless_chromium import CLIENT, chromium, run_page, serve, three_installed  # noqa: E402
from sh_probes_addon import cli
from sh_probes_addon.export_three import THREE_FROM_BLENDER
from sh_probes_addon.volume import ProbeVolume

TOLERANCE = 0.02

# {imports}, {setup} and {read} differ between WebGL and WebGPU; the rest is one page.
PAGE = """<!doctype html>
<html><body><canvas id="view" width="4" height="4"></canvas>
<script type="importmap">{{"imports": {imports}}}</script>
<script type="module">
import * as THREE from 'three';
import {{ loadSHProbeGrid }} from '/three/sh-probes-three.js';

const report = ( value ) => fetch( '/result', {{ method: 'POST', body: JSON.stringify( value ) }} );

async function main() {{
  const cases = await ( await fetch( '/cases.json' ) ).json();
  const canvas = document.getElementById( 'view' );
  {setup}
  const scene = new THREE.Scene();
  scene.add( grid );
  // A 1 mm white Lambert quad, seen face on through a 0.4 mm orthographic window: every pixel is its centre.
  const quad = new THREE.Mesh( new THREE.PlaneGeometry( 1e-3, 1e-3 ),
                              new THREE.MeshLambertMaterial( {{ color: 0xffffff }} ) );
  scene.add( quad );
  const camera = new THREE.OrthographicCamera( -2e-4, 2e-4, 2e-4, -2e-4, 1e-3, 1 );
  const results = [];
  for ( const {{ point, normal }} of cases ) {{
    const p = new THREE.Vector3().fromArray( point ), n = new THREE.Vector3().fromArray( normal ).normalize();
    quad.position.copy( p );
    quad.quaternion.setFromUnitVectors( new THREE.Vector3( 0, 0, 1 ), n );
    camera.up.set( ...( Math.abs( n.y ) > 0.9 ? [ 1, 0, 0 ] : [ 0, 1, 0 ] ) );
    camera.position.copy( p ).addScaledVector( n, 0.01 );
    camera.lookAt( p );
    renderer.setRenderTarget( target );
    renderer.render( scene, camera );
    const pixels = {read};
    const channel = ( c ) => Array.from( pixels.filter( ( _, i ) => i % 4 === c ) );
    results.push( {{ mean: [ 0, 1, 2 ].map( ( c ) => channel( c ).reduce( ( a, b ) => a + b ) / 16 ),
                    spread: [ 0, 1, 2 ].map( ( c ) => Math.max( ...channel( c ) ) - Math.min( ...channel( c ) ) ) }} );
  }}
  await report( {{ results }} );
}}
main().catch( ( error ) => report( {{ error: String( error && error.stack || error ) }} ) );
</script></body></html>
"""
MODULES = "/three/node_modules/three/"
BACKENDS = {
    "webgl": {
        "imports": {"three": MODULES + "build/three.module.js", "three/addons/": MODULES + "examples/jsm/"},
        "setup": "const renderer = new THREE.WebGLRenderer( { canvas } );\n"
                 "  const target = new THREE.WebGLRenderTarget( 4, 4, { type: THREE.FloatType } );\n"
                 "  const grid = await loadSHProbeGrid( '/export/probes.json' );",
        "read": "new Float32Array( 64 ); renderer.readRenderTargetPixels( target, 0, 0, 4, 4, pixels )",
        "flags": (),
    },
    "webgpu": {
        "imports": {"three": MODULES + "build/three.webgpu.js", "three/webgpu": MODULES + "build/three.webgpu.js",
                    "three/tsl": MODULES + "build/three.tsl.js", "three/addons/": MODULES + "examples/jsm/"},
        "setup": "const { LightProbeGrid } = await import( 'three/addons/lighting/LightProbeGrid.js' );\n"
                 "  const renderer = new THREE.WebGPURenderer( { canvas } );\n"
                 "  await renderer.init();\n"
                 "  if ( renderer.backend.isWebGPUBackend !== true ) throw new Error( 'no WebGPU adapter' );\n"
                 "  const target = new THREE.RenderTarget( 4, 4, { type: THREE.FloatType } );\n"
                 "  const grid = await loadSHProbeGrid( '/export/probes.json', { GridClass: LightProbeGrid } );",
        "read": "await renderer.readRenderTargetPixelsAsync( target, 0, 0, 4, 4 )",
        "flags": ("--enable-unsafe-webgpu", "--use-webgpu-adapter=swiftshader"),
    },
}


def _require_browser():
    missing = [what for what, present in (("chromium", chromium()), ("clients/three/node_modules (npm ci)",
                                                                       three_installed())) if not present]
    if missing:
        message = f"missing {' and '.join(missing)}: run scripts/setup_browser.sh"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


def _source_volume(rng):
    """A 4 x 3 x 2 grid of non-cubic cells, off the origin, bands 0-2 varying per probe, lit enough in every
    direction that three.js's clamp at zero never acts."""
    resolution = (4, 3, 2)
    world_from_grid = np.eye(4)
    world_from_grid[:3, :3] = np.diag([0.5, 0.8, 0.6])
    world_from_grid[:3, 3] = [-0.4, 1.0, 0.3]
    coefficients = rng.normal(scale=0.25, size=resolution + (9, 3))
    coefficients[..., 0, :] = rng.uniform(1.5, 3.0, size=resolution + (3,))
    return ProbeVolume(resolution, world_from_grid, 2, coefficients)


def _cases(volume, rng, count):
    """Points and normals in the volume's box (some in the outer half cells, where three.js clamps), kept
    where the half-cell offset still lands inside the box (three.js's test for using the grid)."""
    spacing = np.diag(volume.world_from_grid[:3, :3])
    lower = volume.world_from_grid[:3, 3] - 0.5 * spacing
    upper = lower + spacing * volume.resolution
    points, normals = [], []
    while len(points) < count:
        point = rng.uniform(lower, upper)
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        sample = point + 0.5 * spacing * normal
        if np.all(sample > lower + 0.02 * spacing) and np.all(sample < upper - 0.02 * spacing):
            points.append(point)
            normals.append(normal)
    return np.array(points), np.array(normals), spacing


@pytest.mark.parametrize("backend", BACKENDS)
def test_three_js_grid_matches_probe_volume(tmp_path, rng, backend):
    """LightProbeGridWebGL under WebGLRenderer, and LightProbeGrid under WebGPURenderer (SwiftShader's
    WebGPU adapter), given the same export."""
    _require_browser()
    volume = _source_volume(rng)
    volume.save(tmp_path / "volume.exr")
    assert cli.main(["export-three", str(tmp_path / "volume.exr"), "--out", str(tmp_path / "export")]) == 0
    points, normals, spacing = _cases(volume, rng, 24)
    cases = [{"point": (THREE_FROM_BLENDER @ p).tolist(), "normal": (THREE_FROM_BLENDER @ n).tolist()}
             for p, n in zip(points, normals)]
    page = BACKENDS[backend]
    html = PAGE.format(imports=json.dumps(page["imports"]), setup=page["setup"], read=page["read"])
    routes = {"/test.html": html.encode(), "/cases.json": json.dumps(cases).encode(), "/three/": CLIENT,
              "/export/": str(tmp_path / "export")}
    with serve(routes) as (base, results):
        answer = run_page(base, results, "/test.html", flags=page["flags"])
    assert "error" not in answer, answer.get("error")
    shown = np.array([result["mean"] for result in answer["results"]])
    expected = volume.irradiance(points + 0.5 * spacing * normals, normals) / math.pi
    relative = np.abs(shown - expected) / expected
    print(f"three.js {backend} grid vs ProbeVolume.irradiance at {len(points)} points: max relative error "
          f"{relative.max():.2e}")
    assert relative.max() < TOLERANCE, relative.max(axis=1)
    # The 1 mm quad is uniform to rounding, so each pixel is the value at its centre.
    assert np.max([result["spread"] for result in answer["results"]]) < 1e-3 * expected.max()


def test_example_page_shows_the_demo_export():
    """example.html loads the committed demo (room.glb, probes.json) and renders it. Most of the picture is
    walls and furniture lit by the grid alone, so the median linear value (0.28 in the committed demo) is
    the grid's light: without it the picture would be black but for the sky and the ceiling panel."""
    _require_browser()
    with serve({"/": CLIENT}) as (base, results):
        answer = run_page(base, results, "/example.html?report&width=64&height=48", window=(64, 48))
    assert "error" not in answer, answer.get("error")
    assert answer["png"].startswith("data:image/png;base64,")
    assert 0.1 < answer["median"] < 2.0
    assert 0.01 < answer["exposure"] < 100.0
