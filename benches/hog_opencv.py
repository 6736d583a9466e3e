# OpenCV reference for benches/descriptors.rs: HOG over the whole image (8x8 cells, 16x16 blocks, stride 8,
# 9 bins, the same layout as placerec's HOG) and JPEG decode of a 640x480 procedural image, one thread,
# medians of wall and CPU (thread) time. Not run by cargo; a measuring aid only:
#   python3 -m venv /tmp/cvref && /tmp/cvref/bin/pip install numpy 'opencv-python-headless<5'
#   /tmp/cvref/bin/python benches/hog_opencv.py
import time, numpy as np, cv2
cv2.setNumThreads(1)
def procedural(w, h):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    fx, fy = xs / w, ys / h
    rng = np.random.default_rng(1)
    noise = rng.integers(-8, 9, size=(h, w)).astype(np.float32)
    sky = 200 - 120 * fy
    tex = 30 * (np.sin(xs * 0.31) * np.cos(ys * 0.17))
    bld = np.where(((xs // 80) % 2 == 0) & (fy > 0.35), -60, 0)
    win = np.where((fy > 0.45) & (xs % 23 < 9) & (ys % 31 < 12), 50, 0)
    base = sky + tex + bld + win + noise
    r = np.clip(base + 20 * fx, 0, 255); g = np.clip(base - 10 * fy, 0, 255); b = np.clip(base + 30 * (1 - fy), 0, 255)
    return np.dstack([b, g, r]).astype(np.uint8)
def med(f, n):
    ts = []
    for _ in range(n):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    return sorted(ts)[len(ts)//2] * 1e3
img = procedural(640, 480)
ok, jpg = cv2.imencode('.jpg', img, [cv2.IMWRITE_JPEG_QUALITY, 90]); jpg = jpg.tobytes()
print('jpeg bytes', len(jpg))
buf = np.frombuffer(jpg, np.uint8)
print('cv2.imdecode 640x480 ms', round(med(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), 200), 3))
gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
for (w, h) in [(640, 480), (320, 240)]:
    g = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    hog = cv2.HOGDescriptor((w, h), (16, 16), (8, 8), (8, 8), 9)
    print(f'cv2 HOG {w}x{h} gray ms', round(med(lambda: hog.compute(g), 100), 3), 'len', hog.compute(g).size)
def med_cpu(f, n):
    ts = []
    for _ in range(n):
        t = time.thread_time_ns(); f(); ts.append(time.thread_time_ns() - t)
    return sorted(ts)[len(ts)//2] / 1e6
print('CPU-time medians:')
print('cpu cv2.imdecode 640x480 ms', round(med_cpu(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), 300), 3))
# libjpeg-turbo straight to gray (it too skips chroma): the like-for-like of decode_gray.
print('cpu cv2.imdecode 640x480 gray ms', round(med_cpu(lambda: cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), 300), 3))
# libjpeg-turbo's DCT-domain downscaling to gray (1/2, 1/4, 1/8): what issue 12's decode target would
# need from the decoder; 1/4 (160x120) is the smallest that still covers the 128x64 working frame.
for scale, flag in [(2, cv2.IMREAD_REDUCED_GRAYSCALE_2), (4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
                    (8, cv2.IMREAD_REDUCED_GRAYSCALE_8)]:
    print(f'cpu cv2.imdecode 640x480 gray 1/{scale} ms', round(med_cpu(lambda: cv2.imdecode(buf, flag), 300), 3))
for (w, h) in [(640, 480), (320, 240)]:
    g = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    hog = cv2.HOGDescriptor((w, h), (16, 16), (8, 8), (8, 8), 9)
    print(f'cpu cv2 HOG {w}x{h} gray ms', round(med_cpu(lambda: hog.compute(g), 200), 3))
