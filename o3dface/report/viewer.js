// The report's 3D view: the head (textured or vertex-coloured), the calibrated cameras as
// frusta and the S1 / S2 points, orbit and zoom with OrbitControls. Runs after the inlined
// three.js (THREE, __orbit_controls); reads the scene from <script id="o3dface-scene">.
// Status for a reader or a test: html[data-viewer] = "ready" after the first frame with
// the texture (html[data-canvas] = the canvas's "left,top,width,height" in CSS pixels),
// "error" (message in #errors) when anything failed.
(() => {
  const status = document.documentElement.dataset;
  const scene3d = JSON.parse(document.getElementById("o3dface-scene").textContent);
  const canvas = document.getElementById("view3d");
  const decode = (text, Type) => {
    const bytes = Uint8Array.from(atob(text), (c) => c.charCodeAt(0));
    return new Type(bytes.buffer);
  };
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setClearColor(new THREE.Color(scene3d.background));
  const world = new THREE.Scene();
  world.add(new THREE.AmbientLight(0xffffff, 1.2));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  world.add(sun);

  const mesh = scene3d.mesh;
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(decode(mesh.positions, Float32Array), 3));
  geometry.setAttribute("normal", new THREE.BufferAttribute(decode(mesh.normals, Float32Array), 3));
  geometry.setIndex(new THREE.BufferAttribute(decode(mesh.indices, Uint32Array), 1));
  const material = new THREE.MeshLambertMaterial({ side: THREE.DoubleSide });
  if (mesh.colors) {
    geometry.setAttribute("color", new THREE.BufferAttribute(decode(mesh.colors, Float32Array), 3));
    material.vertexColors = true;
  }
  world.add(new THREE.Mesh(geometry, material));

  const layers = {};
  const points = (data, colour, size, onTop) => {
    const cloud = new THREE.BufferGeometry();
    cloud.setAttribute("position", new THREE.BufferAttribute(decode(data, Float32Array), 3));
    const object = new THREE.Points(cloud, new THREE.PointsMaterial({ color: colour, size, sizeAttenuation: false, depthTest: !onTop }));
    object.renderOrder = onTop ? 1 : 0;
    world.add(object);
    return object;
  };
  if (scene3d.s1) layers.s1 = points(scene3d.s1, 0xe62828, 9, true);  // S1 drawn over the head
  if (scene3d.s2) layers.s2 = points(scene3d.s2, 0x2878e6, 2, false);
  if (scene3d.frusta) {
    const lines = new THREE.BufferGeometry();
    lines.setAttribute("position", new THREE.BufferAttribute(decode(scene3d.frusta, Float32Array), 3));
    layers.cameras = new THREE.LineSegments(lines, new THREE.LineBasicMaterial({ color: 0x202020 }));
    world.add(layers.cameras);
  }

  const [cx, cy, cz] = scene3d.target;
  const camera = new THREE.PerspectiveCamera(40, 1, scene3d.radius / 100, scene3d.radius * 100);
  const controls = new __orbit_controls.OrbitControls(camera, canvas);
  controls.target.set(cx, cy, cz);
  const yaw = 0.6, pitch = 0.55;  // radians: a three-quarter view from above the cameras
  camera.position.set(cx + scene3d.distance * Math.sin(yaw) * Math.cos(pitch), cy + scene3d.distance * Math.sin(pitch),
                      cz + scene3d.distance * Math.cos(yaw) * Math.cos(pitch));
  controls.update();

  const render = () => {
    const { clientWidth: w, clientHeight: h } = canvas;
    if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) || canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
      renderer.setSize(w, h, false);
      camera.aspect = w / h;
      camera.updateProjectionMatrix();
    }
    sun.position.copy(camera.position).add(new THREE.Vector3(0, scene3d.radius, 0));
    renderer.render(world, camera);
  };
  controls.addEventListener("change", render);
  window.addEventListener("resize", render);
  for (const box of document.querySelectorAll("input[data-layer]")) {
    const layer = layers[box.dataset.layer];
    if (!layer) { box.disabled = true; continue; }
    box.addEventListener("change", () => { layer.visible = box.checked; render(); });
  }

  const ready = () => {
    render();
    const box = canvas.getBoundingClientRect();
    status.canvas = [box.left, box.top, box.width, box.height].map(Math.round).join(",");
    if (status.viewer !== "error") status.viewer = "ready";
  };
  if (mesh.texture) {
    new THREE.TextureLoader().load(mesh.texture, (texture) => {
      texture.flipY = false;  // glTF's texture coordinates: v runs down the image
      texture.colorSpace = THREE.SRGBColorSpace;
      geometry.setAttribute("uv", new THREE.BufferAttribute(decode(mesh.uvs, Float32Array), 2));
      material.map = texture;
      material.needsUpdate = true;
      ready();
    }, undefined, () => { throw new Error("the head's texture could not be decoded"); });
  } else {
    ready();
  }
})();
