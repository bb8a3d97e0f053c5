// The page of `nvs view`: the run's splats (Spark on three.js), its cameras to snap to, the ground truth
// of a test camera beside the view, the metrics, and the training's progress, followed live.
//
// URL parameters: camera=K opens at camera K; width=W&height=H renders it at that size (intrinsics
// scaled). window.nvsView tells a test what is on screen.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { SparkRenderer, SplatMesh } from '@sparkjsdev/spark';

const params = new URLSearchParams(location.search);
const state = (window.nvsView = {
  version: null, // the model shown (its file's version)
  step: null, // the training step of that model, when its file names it
  camera: null, // the camera snapped to, or null in free view
  frames: 0, // frames drawn since the model or the view last changed
  error: null,
});
window.addEventListener('error', (e) => (state.error = String(e.message || e)));
window.addEventListener('unhandledrejection', (e) => (state.error = String(e.reason)));

const main = document.getElementById('main');
const canvas = document.getElementById('view');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
// nvs's rasterizer adds 0.3 px² to each splat's screen covariance without changing its opacity (3DGS);
// preBlurAmount is that, blurAmount the anti-aliased variant nvs does not train with.
const spark = new SparkRenderer({ renderer, preBlurAmount: 0.3, blurAmount: 0.0, minAlpha: 1 / 255 });
scene.add(spark);
const controls = new OrbitControls(camera, canvas);

let run = { cameras: [], metrics: null, background: null };
let splats = null;
let loading = false;
let sceneCentre = new THREE.Vector3();
let sceneSize = 1;
let moved = false; // the user has moved the view

function markChanged() {
  state.frames = 0;
}

// The point nearest to the training cameras' optical axes (least squares) and their median distance
// to it: where to orbit, and how far a step of flight goes.
function frameCameras(cameras) {
  const a = new THREE.Matrix3().set(0, 0, 0, 0, 0, 0, 0, 0, 0);
  const ae = a.elements;
  const b = new THREE.Vector3();
  const centres = [];
  for (const c of cameras) {
    const m = c.camera_to_world;
    const o = new THREE.Vector3(m[0][3], m[1][3], m[2][3]);
    const d = new THREE.Vector3(m[0][2], m[1][2], m[2][2]).normalize();
    centres.push(o);
    // (I - d dᵀ) summed, and (I - d dᵀ) o summed.
    const p = [
      [1 - d.x * d.x, -d.x * d.y, -d.x * d.z],
      [-d.y * d.x, 1 - d.y * d.y, -d.y * d.z],
      [-d.z * d.x, -d.z * d.y, 1 - d.z * d.z],
    ];
    for (let r = 0; r < 3; r++) {
      for (let k = 0; k < 3; k++) ae[k * 3 + r] += p[r][k];
    }
    b.x += p[0][0] * o.x + p[0][1] * o.y + p[0][2] * o.z;
    b.y += p[1][0] * o.x + p[1][1] * o.y + p[1][2] * o.z;
    b.z += p[2][0] * o.x + p[2][1] * o.y + p[2][2] * o.z;
  }
  if (centres.length >= 2 && Math.abs(a.determinant()) > 1e-9) {
    sceneCentre = b.applyMatrix3(a.clone().invert());
  } else if (centres.length) {
    sceneCentre = centres[0].clone();
  }
  const distances = centres.map((o) => o.distanceTo(sceneCentre)).sort((x, y) => x - y);
  if (distances.length) sceneSize = Math.max(distances[distances.length >> 1], 1e-3);
  // Up is where the cameras' "up" (−y in OpenCV axes) points on average.
  const up = new THREE.Vector3();
  for (const c of cameras) {
    const m = c.camera_to_world;
    up.sub(new THREE.Vector3(m[0][1], m[1][1], m[2][1]));
  }
  if (up.lengthSq() > 1e-9) camera.up.copy(up.normalize());
}

function setCanvasSize(width, height) {
  renderer.setSize(width, height, true);
  markChanged();
}

// The size a camera is shown at: the URL's, or the camera's fitted into the free space.
function shownSize(c) {
  const w = Number(params.get('width'));
  const h = Number(params.get('height'));
  if (w > 0 && h > 0 && Number(params.get('camera')) === c.index) return [w, h];
  const truth = c.split === 'test' && c.image;
  const room = [main.clientWidth / (truth ? 2 : 1) - 12, main.clientHeight - 40];
  const scale = Math.min(room[0] / c.width, room[1] / c.height);
  return [Math.max(1, Math.round(c.width * scale)), Math.max(1, Math.round(c.height * scale))];
}

// Snaps the view to camera `index`: its pose and its intrinsics (focal lengths and principal point),
// OpenCV axes turned into three.js's (y up, looking down −z).
function showCamera(index) {
  const c = run.cameras[index];
  if (!c) return;
  state.camera = index;
  const [w, h] = shownSize(c);
  const sx = w / c.width;
  const sy = h / c.height;
  const [fx, fy, cx, cy] = [c.fx * sx, c.fy * sy, c.cx * sx, c.cy * sy];
  setCanvasSize(w, h);
  const m = c.camera_to_world;
  const pose = new THREE.Matrix4().set(
    m[0][0], -m[0][1], -m[0][2], m[0][3],
    m[1][0], -m[1][1], -m[1][2], m[1][3],
    m[2][0], -m[2][1], -m[2][2], m[2][3],
    0, 0, 0, 1,
  );
  pose.decompose(camera.position, camera.quaternion, new THREE.Vector3());
  camera.updateMatrixWorld(true);
  const near = 0.01 * sceneSize;
  const far = 1000 * sceneSize;
  camera.near = near;
  camera.far = far;
  camera.fov = THREE.MathUtils.radToDeg(2 * Math.atan(h / (2 * fy)));
  camera.aspect = w / h;
  camera.projectionMatrix.set(
    (2 * fx) / w, 0, 1 - (2 * cx) / w, 0,
    0, (2 * fy) / h, (2 * cy) / h - 1, 0,
    0, 0, -(far + near) / (far - near), (-2 * far * near) / (far - near),
    0, 0, -1, 0,
  );
  camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
  // Orbit about the point ahead of the camera as far as the scene's centre.
  const forward = new THREE.Vector3(m[0][2], m[1][2], m[2][2]).normalize();
  const ahead = Math.max(forward.dot(sceneCentre.clone().sub(camera.position)), 0.1 * sceneSize);
  controls.target.copy(camera.position).addScaledVector(forward, ahead);
  for (const button of document.querySelectorAll('#cameras button')) {
    button.classList.toggle('current', Number(button.dataset.index) === index);
  }
  const truth = document.getElementById('truth');
  if (c.split === 'test' && c.image) {
    const img = document.getElementById('truth-image');
    img.width = w;
    img.height = h;
    img.src = `/image/${index}`;
    truth.style.display = 'flex';
  } else {
    truth.style.display = 'none';
  }
}

// Free view: the whole panel, a plain perspective at the current field of view.
function freeView() {
  state.camera = null;
  document.getElementById('truth').style.display = 'none';
  for (const button of document.querySelectorAll('#cameras button')) button.classList.remove('current');
  setCanvasSize(main.clientWidth, main.clientHeight);
  camera.aspect = main.clientWidth / Math.max(main.clientHeight, 1);
  camera.updateProjectionMatrix();
}

// Any orbit, pan or zoom leaves the camera's own projection for a plain one.
controls.addEventListener('start', () => {
  moved = true;
  if (state.camera !== null) {
    camera.updateProjectionMatrix();
    state.camera = null;
    for (const button of document.querySelectorAll('#cameras button')) button.classList.remove('current');
  }
});
controls.addEventListener('change', markChanged);

window.addEventListener('keydown', (event) => {
  const moves = {
    w: [0, 0, -1], s: [0, 0, 1], a: [-1, 0, 0], d: [1, 0, 0], q: [0, -1, 0], e: [0, 1, 0],
  };
  if (event.key === 'Escape') {
    moved = true;
    return freeView();
  }
  const move = moves[event.key.toLowerCase()];
  if (!move) return;
  moved = true;
  if (state.camera !== null) {
    camera.updateProjectionMatrix();
    state.camera = null;
  }
  const step = new THREE.Vector3(...move).applyQuaternion(camera.quaternion).multiplyScalar(0.03 * sceneSize);
  camera.position.add(step);
  controls.target.add(step);
  markChanged();
});
window.addEventListener('resize', () => {
  if (state.camera === null) freeView();
  else showCamera(state.camera);
});

function listCameras() {
  const list = document.getElementById('cameras');
  list.replaceChildren();
  for (const c of run.cameras) {
    const button = document.createElement('button');
    button.dataset.index = c.index;
    button.textContent = `${c.split === 'test' ? 'test' : 'train'} · ${c.file}`;
    button.addEventListener('click', () => {
      moved = true;
      showCamera(c.index);
    });
    list.appendChild(button);
  }
}

function showMetrics() {
  const table = document.getElementById('metrics');
  const m = run.metrics;
  const rows = [];
  const number = (v, digits) => (typeof v === 'number' ? v.toFixed(digits) : '—');
  if (m) {
    rows.push(['PSNR', `${number(m.psnr, 2)} dB`], ['SSIM', number(m.ssim, 4)]);
    rows.push(['LPIPS alex', number(m.lpips_alex, 4)], ['LPIPS vgg', number(m.lpips_vgg, 4)]);
    rows.push(['test views', m.views], ['steps', m.steps], ['Gaussians', m.gaussians]);
  }
  table.replaceChildren(
    ...(rows.length ? rows : [['none yet', '']]).map(([k, v]) => {
      const tr = document.createElement('tr');
      tr.innerHTML = '<td></td><td></td>';
      tr.children[0].textContent = k;
      tr.children[1].textContent = v ?? '—';
      return tr;
    }),
  );
}

async function loadRun() {
  run = await (await fetch('/api/run')).json();
  document.getElementById('name').textContent = run.name ?? 'nvs view';
  if (run.background) {
    const [r, g, b] = run.background;
    renderer.setClearColor(new THREE.Color().setRGB(r, g, b, THREE.SRGBColorSpace), 1);
    // Transparent ground truth is shown on the background the run composites it on.
    const css = `rgb(${[r, g, b].map((v) => Math.round(255 * v)).join(',')})`;
    document.getElementById('truth-image').style.background = css;
  }
  const training = run.cameras.filter((c) => c.split !== 'test');
  frameCameras(training.length ? training : run.cameras);
  listCameras();
  showMetrics();
}

// The training step a snapshot names in its PLY header ("comment nvs step N"), or null: read from the
// bytes on screen, so the label cannot belong to another snapshot than the one drawn.
function snapshotStep(bytes) {
  const head = new TextDecoder('latin1').decode(bytes.subarray(0, Math.min(bytes.length, 1 << 16)));
  const end = head.indexOf('end_header');
  const match = /^comment nvs step (\d+)\s*$/m.exec(end < 0 ? head : head.slice(0, end));
  return match ? Number(match[1]) : null;
}

async function loadSplats(version) {
  loading = true;
  try {
    const response = await fetch(`/splats.ply?v=${encodeURIComponent(version)}`);
    if (!response.ok) return;
    const bytes = new Uint8Array(await response.arrayBuffer());
    // Before Spark takes the bytes (its worker may take the buffer over).
    const step = snapshotStep(bytes);
    const mesh = new SplatMesh({ fileBytes: bytes, fileType: 'ply' });
    await mesh.initialized;
    scene.add(mesh);
    if (splats) {
      scene.remove(splats);
      splats.dispose();
    }
    splats = mesh;
    if (!run.cameras.length && run.frame && !moved) {
      // A PLY without cameras: in front of the bulk of its splats.
      sceneCentre.fromArray(run.frame.centre);
      sceneSize = run.frame.radius;
      camera.position.copy(sceneCentre).add(new THREE.Vector3(0, 0, 2.5 * sceneSize));
      camera.near = 0.01 * sceneSize;
      camera.far = 1000 * sceneSize;
      camera.updateProjectionMatrix();
      controls.target.copy(sceneCentre);
      controls.update();
    }
    state.version = version;
    state.step = step;
    markChanged();
  } finally {
    loading = false;
  }
}

function showProgress(progress) {
  const status = document.getElementById('status');
  if (!progress) {
    status.textContent = state.version ? '' : 'waiting for the first snapshot…';
    return;
  }
  const loss = typeof progress.loss === 'number' ? progress.loss.toFixed(4) : '—';
  const shown = state.step ?? '—';
  status.textContent =
    `${progress.training ? 'training' : 'trained'}: step ${progress.step} of ${progress.steps}, ` +
    `loss ${loss}, ${progress.gaussians} Gaussians (showing step ${shown})`;
}

async function poll() {
  try {
    const { version, progress } = await (await fetch('/api/progress')).json();
    if (version && version !== state.version && !loading) {
      await loadRun();
      await loadSplats(version);
      if (state.camera !== null) showCamera(state.camera);
      else if (!moved) showFirstCamera();
    }
    showProgress(progress);
  } catch (e) {
    // The server went away (nvs train ended): keep the last model on screen.
    document.getElementById('status').textContent = 'the server is not answering';
  }
}

// The first training camera, until the user moves the view (a run in progress may have no cameras yet).
function showFirstCamera() {
  const first = run.cameras.find((c) => c.split !== 'test');
  if (first) showCamera(first.index);
  else freeView();
}

await loadRun();
const asked = params.get('camera');
if (asked !== null && run.cameras[Number(asked)]) showCamera(Number(asked));
else showFirstCamera();
await poll();
setInterval(poll, 1000);
renderer.setAnimationLoop(() => {
  renderer.render(scene, camera);
  state.frames += 1;
});
