// The 3D view of report.html (docs/report.md, "The 3D view"): the folder's material.gltf on its
// quad, rendered by three.js (MeshPhysicalMaterial, through GLTFLoader: KHR_materials_anisotropy
// and KHR_materials_specular) under a point light that the user drags, with an optional room
// environment.  A classic script (no modules), so the page works from file:// as over http: it
// reads two globals set by the scripts before it, SVBRDF_THREE (three.bundle.js) and
// SVBRDF_MATERIAL (material.js: the glTF document with its buffer and images as data: URIs).
//
// Mouse: left-drag moves the light over the sample; right-drag turns the view; the wheel zooms.
// Touch: one finger moves the light, two turn and zoom.  Nothing is drawn except on a change.
//
// window.svbrdfViewer is the view's state, for people and tests alike: ready, error, renders
// (frames drawn), material (what three.js built), and setLight(x, z), lightPosition(),
// setEnvironment(on), render().
(function () {
  'use strict';
  const root = document.getElementById('viewer');
  if (!root) return;
  const statusLine = root.querySelector('.viewer-status');
  const api = { ready: false, error: null, renders: 0, material: null };
  window.svbrdfViewer = api;

  function fail(message) {
    api.error = message;
    statusLine.textContent = message;
    statusLine.classList.add('warn');
    console.error('3D view: ' + message);
  }

  const lib = window.SVBRDF_THREE;
  const data = window.SVBRDF_MATERIAL;
  if (!lib) return fail('three.js did not load (report/three.bundle.js)');
  if (!data || !data.gltf) return fail('the material did not load (report/material.js)');
  const { THREE, GLTFLoader, OrbitControls, RoomEnvironment } = lib;

  const canvas = root.querySelector('canvas');
  const inputs = {
    environment: root.querySelector('#viewer-environment'),
    marker: root.querySelector('#viewer-marker'),
    height: root.querySelector('#viewer-height'),
    exposure: root.querySelector('#viewer-exposure'),
    reset: root.querySelector('#viewer-reset'),
  };
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
  } catch (e) {
    return fail('this browser gives the page no WebGL: ' + e.message);
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  renderer.toneMapping = THREE.NeutralToneMapping;  // Khronos PBR Neutral: keeps base colours

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x1e1e1e);
  scene.environmentIntensity = 0.6;  // the room beside the point light, not over it
  const camera = new THREE.PerspectiveCamera(45, 1.5, 0.001, 100);
  const controls = new OrbitControls(camera, canvas);
  controls.mouseButtons = { LEFT: null, MIDDLE: THREE.MOUSE.DOLLY, RIGHT: THREE.MOUSE.ROTATE };
  controls.touches = { ONE: null, TWO: THREE.TOUCH.DOLLY_ROTATE };
  controls.maxPolarAngle = Math.PI / 2 - 0.02;  // stay above the sample
  controls.addEventListener('change', render);

  const light = new THREE.PointLight(0xffffff, 1, 0, 2);  // candela, inverse-square falloff
  const marker = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 8),
    new THREE.MeshBasicMaterial({ color: 0xffe08a, toneMapped: false }));
  scene.add(light, marker);

  let size = 0.05;  // the sample's larger side, metres (set from the glTF)
  let envMap = null;
  const plane = new THREE.Plane(new THREE.Vector3(0, 1, 0), 0);  // the sample's plane, y = 0
  const raycaster = new THREE.Raycaster();
  const pointer = new THREE.Vector2();
  const hit = new THREE.Vector3();

  function render() {
    renderer.render(scene, camera);
    api.renders += 1;
  }

  function resize() {
    const w = Math.max(1, canvas.clientWidth), h = Math.max(1, canvas.clientHeight);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    render();
  }

  function lightHeight() { return parseFloat(inputs.height.value) * size; }

  function setLight(x, z) {
    const r = Math.hypot(x, z), rmax = 1.5 * size;  // keep the light near the sample
    if (r > rmax) { x *= rmax / r; z *= rmax / r; }
    const h = lightHeight();
    light.position.set(x, h, z);
    light.intensity = 3 * (0.4 * size) ** 2;  // irradiance 3 below a light 0.4 sizes high
    marker.position.copy(light.position);
    marker.scale.setScalar(0.015 * size);
    render();
  }

  function home() {
    // camera 1.5 sizes from the centre, 60 degrees above the sample's front edge; the light
    // where its mirror highlight falls on the centre: L_xz = -C_xz h_L / h_C
    const elevation = Math.PI / 3, distance = 1.5 * size;
    camera.position.set(0, distance * Math.sin(elevation), distance * Math.cos(elevation));
    controls.target.set(0, 0, 0);
    controls.update();
    setLight(0, -lightHeight() / Math.tan(elevation));
  }

  function setEnvironment(on) {
    if (on && !envMap) {
      const pmrem = new THREE.PMREMGenerator(renderer);
      envMap = pmrem.fromScene(new RoomEnvironment(), 0.04).texture;
      pmrem.dispose();
    }
    scene.environment = on ? envMap : null;
    inputs.environment.checked = !!on;
    render();
  }

  function lightFromPointer(event) {
    const box = canvas.getBoundingClientRect();
    pointer.set(((event.clientX - box.left) / box.width) * 2 - 1, -((event.clientY - box.top) / box.height) * 2 + 1);
    raycaster.setFromCamera(pointer, camera);
    if (raycaster.ray.intersectPlane(plane, hit)) setLight(hit.x, hit.z);
  }

  let dragging = null;  // the pointer that moves the light
  canvas.addEventListener('pointerdown', (event) => {
    if (event.button !== 0 || dragging !== null || !event.isPrimary) return;
    dragging = event.pointerId;
    lightFromPointer(event);
  });
  canvas.addEventListener('pointermove', (event) => { if (event.pointerId === dragging) lightFromPointer(event); });
  const release = (event) => { if (event.pointerId === dragging) dragging = null; };
  canvas.addEventListener('pointerup', release);
  canvas.addEventListener('pointercancel', release);

  inputs.environment.addEventListener('change', () => setEnvironment(inputs.environment.checked));
  inputs.marker.addEventListener('change', () => { marker.visible = inputs.marker.checked; render(); });
  inputs.height.addEventListener('input', () => setLight(light.position.x, light.position.z));
  inputs.exposure.addEventListener('input', () => {
    renderer.toneMappingExposure = 2 ** parseFloat(inputs.exposure.value);
    render();
  });
  inputs.reset.addEventListener('click', home);

  function describe(mesh) {
    const m = mesh.material;
    const map = m.map && m.map.image;
    return {
      type: m.type,
      anisotropy: m.anisotropy ?? null,
      anisotropyMap: !!m.anisotropyMap,
      specularColorMap: !!m.specularColorMap,
      normalMap: !!m.normalMap,
      roughnessMap: !!m.roughnessMap,
      map: !!m.map,
      texels: map ? [map.width, map.height] : null,
      three: THREE.REVISION,
    };
  }

  statusLine.textContent = 'loading ' + data.file + ' …';
  new GLTFLoader().parse(data.gltf, '', (gltf) => {
    scene.add(gltf.scene);
    const box = new THREE.Box3().setFromObject(gltf.scene);
    const extent = box.getSize(new THREE.Vector3());
    size = Math.max(extent.x, extent.z) || size;
    gltf.scene.position.sub(box.getCenter(new THREE.Vector3()));  // the sample's centre at the origin
    let mesh = null;
    gltf.scene.traverse((o) => { if (o.isMesh && !mesh) mesh = o; });
    if (!mesh) return fail(data.file + ' holds no mesh');
    api.material = describe(mesh);
    const m = api.material;
    const yes = (b) => (b ? 'yes' : 'no');
    statusLine.textContent = `${data.file}: ${(extent.x * 1000).toFixed(1)} × ${(extent.z * 1000).toFixed(1)} mm, ` +
      (m.texels ? `${m.texels[0]} × ${m.texels[1]} texels, ` : '') +
      `three.js r${m.three} ${m.type}; anisotropy map (KHR_materials_anisotropy) ${yes(m.anisotropyMap)}, ` +
      `specular colour map (KHR_materials_specular) ${yes(m.specularColorMap)}, normal map ${yes(m.normalMap)}`;
    camera.near = size / 100;
    camera.far = size * 100;
    controls.minDistance = 0.2 * size;
    controls.maxDistance = 10 * size;
    renderer.toneMappingExposure = 2 ** parseFloat(inputs.exposure.value);
    marker.visible = inputs.marker.checked;
    scene.environment = null;
    if (inputs.environment.checked) setEnvironment(true);
    home();
    if (window.ResizeObserver) new ResizeObserver(resize).observe(canvas);
    resize();
    Object.assign(api, {
      setLight,
      lightPosition: () => light.position.toArray(),
      setEnvironment,
      render,
      ready: true,
    });
  }, (error) => fail('three.js could not read ' + data.file + ': ' + (error && error.message ? error.message : error)));
})();
