// The part of three.js that report.html's 3D view uses (svbrdf_tool/outputs/viewer/report_viewer.js),
// bundled by tools/viewer/build_three_bundle.mjs into one classic script that defines the global
// SVBRDF_THREE = {THREE, GLTFLoader, OrbitControls, RoomEnvironment}.
export * as THREE from 'three';
export { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
export { OrbitControls } from 'three/addons/controls/OrbitControls.js';
export { RoomEnvironment } from 'three/addons/environments/RoomEnvironment.js';
