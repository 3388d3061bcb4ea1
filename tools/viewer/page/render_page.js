// three.js side of tools/viewer/render.mjs: loads one glTF per job, renders it under a
// directional light and returns the canvas as a PNG data URL plus what three.js made of
// the material (so callers can check that the extensions were really used).
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true, alpha: false });
renderer.setPixelRatio(1);
renderer.outputColorSpace = THREE.SRGBColorSpace;
renderer.toneMapping = THREE.NoToneMapping;  // linear radiance -> sRGB, clipped at 1
document.body.appendChild(renderer.domElement);
const loader = new GLTFLoader();

function describe(material, geometry) {
  const m = material;
  return {
    type: m.type,
    anisotropy: m.anisotropy ?? null,
    anisotropyMap: !!m.anisotropyMap,
    specularIntensity: m.specularIntensity ?? null,
    specularColor: m.specularColor ? m.specularColor.toArray() : null,
    specularColorMap: !!m.specularColorMap,
    normalMap: !!m.normalMap,
    roughnessMap: !!m.roughnessMap,
    map: !!m.map,
    metalness: m.metalness,
    alphaTest: m.alphaTest,
    hasTangents: !!geometry.attributes.tangent,
  };
}

window.renderJob = async (job) => {
  const t0 = performance.now();
  renderer.setSize(job.width, job.height, false);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color().fromArray(job.background ?? [0, 0, 0]);
  const gltf = await loader.loadAsync(job.url);
  scene.add(gltf.scene);
  const materials = [];
  gltf.scene.traverse((o) => {
    if (o.isMesh) {
      if (job.specular === false) o.material.specularIntensity = 0;  // F0 = F90 = 0: diffuse only
      materials.push(describe(o.material, o.geometry));
    }
  });
  const L = job.light;
  const light = new THREE.DirectionalLight(new THREE.Color().fromArray(L.color ?? [1, 1, 1]), L.intensity);
  const d = new THREE.Vector3().fromArray(L.direction).normalize();  // direction the light travels
  light.position.copy(d.clone().multiplyScalar(-1));
  light.target.position.set(0, 0, 0);
  scene.add(light, light.target);
  if (job.ambient) scene.add(new THREE.AmbientLight(0xffffff, job.ambient));
  const C = job.camera;
  const camera = new THREE.PerspectiveCamera(C.fov_deg, job.width / job.height, 0.01, 100);
  camera.position.fromArray(C.position);
  camera.up.fromArray(C.up ?? [0, 1, 0]);
  camera.lookAt(new THREE.Vector3().fromArray(C.target ?? [0, 0, 0]));
  renderer.render(scene, camera);
  const gl = renderer.getContext();
  const dbg = gl.getExtension('WEBGL_debug_renderer_info');
  const png = renderer.domElement.toDataURL('image/png');
  gltf.scene.traverse((o) => { if (o.isMesh) { o.geometry.dispose(); o.material.dispose(); } });
  return {
    png,
    ms: performance.now() - t0,
    materials,
    webgl: dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER),
    three: THREE.REVISION,
  };
};
window.viewerReady = true;
