# A peer pipeline beside placerec, on the same templates and the same query bytes (issue 12, item 5):
# OpenCV decode + HOG at placerec's working size (128x64, the same 8x8-cell / 16x16-block / 9-bin
# layout, 3780 values), searched with FAISS flat (exact inner product) and IVF-PQ. Then the same query
# JPEGs are sent to a real `placerec serve` seeded over HTTP with the same training frames (one frame
# per scene, f = 1, so both sides hold one template per place and condition).
#
# Per-query CPU time: the peer's is this process's CPU time over a one-thread pass; placerec's is the
# server process's CPU time (/proc/PID/stat) over its query pass, HTTP and JSON included. q/s: both
# at concurrency 2 on this 2-core machine (the peer with 2 threads, OpenCV and FAISS at 1 thread each;
# placerec with 2 client threads, the client in this process). R@1: the top-ranked place within
# +-tolerance frames of the truth (placerec: `place`, or `closest` when it answers unknown).
#
# Not run by cargo; a measuring aid only (127.0.0.1 only):
#   python3 -m venv /tmp/cvref && /tmp/cvref/bin/pip install numpy 'opencv-python-headless<5' faiss-cpu requests
#   cargo build --release
#   target/release/placerec synth --out /tmp/peer10k --places 10000 \
#       --conditions summer,autumn,winter,dusk,fog --size 160x120 --seed 1
#   /tmp/cvref/bin/python benches/peer_pipeline.py --dataset /tmp/peer10k --places 10000 \
#       --json benches/peer_pipeline-10000.json
import argparse, json, os, random, shutil, socket, subprocess, sys, tempfile, threading, time
from concurrent.futures import ThreadPoolExecutor

import cv2, faiss, numpy as np, requests

cv2.setNumThreads(1)
faiss.omp_set_num_threads(1)
WIN = (128, 64)
HOG = cv2.HOGDescriptor(WIN, (16, 16), (8, 8), (8, 8), 9)


def describe_gray(gray):
    v = HOG.compute(cv2.resize(gray, WIN, interpolation=cv2.INTER_AREA)).reshape(-1).astype(np.float32)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def frame_path(root, condition, i):
    return os.path.join(root, condition, f'frame-{i:05d}.png')


def peer_pass(index, jpegs, threads):
    def one(jpg):
        gray = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_GRAYSCALE)
        _, ids = index.search(describe_gray(gray)[None, :], 5)
        return int(ids[0, 0])
    cpu, wall = time.process_time(), time.perf_counter()
    if threads == 1:
        top = [one(j) for j in jpegs]
    else:
        with ThreadPoolExecutor(threads) as pool:
            top = list(pool.map(one, jpegs))
    return top, time.process_time() - cpu, time.perf_counter() - wall


def free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def cpu_seconds(pid):
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def placerec_pass(args, train, places, jpegs):
    data = tempfile.mkdtemp(prefix='peer-placerec-')
    try:
        key = subprocess.run([args.placerec, 'keys', 'create', '--role', 'admin', '--data-dir', data],
                             check=True, capture_output=True, text=True).stdout.split()[-1]
        port = free_port()
        server = subprocess.Popen([args.placerec, 'serve', '--data-dir', data, '--listen', f'127.0.0.1:{port}',
                                   '--frames-per-scene', '1', '--no-raw-frames', '--set', 'log.level=warn'],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        base, auth = f'http://127.0.0.1:{port}', {'Authorization': f'Bearer {key}'}
        local = threading.local()

        def session():
            if not hasattr(local, 's'):
                local.s = requests.Session()
            return local.s
        http = session()
        for _ in range(100):
            try:
                if http.get(base + '/healthz', timeout=1).ok:
                    break
            except requests.ConnectionError:
                time.sleep(0.1)
        started = time.perf_counter()
        ids = [http.post(base + '/v1/places', json={'name': f'place {p}'}, headers=auth).json()['id']
               for p in range(places)]
        frame_of = {pid: p for p, pid in enumerate(ids)}

        def upload(job):
            p, condition = job
            with open(frame_path(args.dataset, condition, p), 'rb') as f:
                png = f.read()
            r = session().post(f'{base}/v1/places/{ids[p]}/scenes', headers=auth,
                          files={'meta': (None, json.dumps({'condition': condition}), 'application/json'),
                                 'frame': ('frame.png', png, 'image/png')})
            if r.status_code >= 300:
                raise RuntimeError(f'upload {p} {condition}: {r.status_code} {r.text[:200]}')
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(upload, [(p, c) for c in train for p in range(places)]))
        seed_s = time.perf_counter() - started
        started = time.perf_counter()
        job = http.post(base + '/v1/admin/retrain', json={}, headers=auth).json()['id']
        while True:
            state = http.get(f'{base}/v1/admin/jobs/{job}', headers=auth).json()['state']
            if state in ('succeeded', 'failed', 'cancelled'):
                break
            time.sleep(0.5)
        if state != 'succeeded':
            raise RuntimeError(f'retrain {job} ended {state}')
        train_s = time.perf_counter() - started

        def query(jpg):
            r = session().post(base + '/v1/query', data=jpg, headers={**auth, 'Content-Type': 'image/jpeg'})
            answer = r.json()
            top = answer.get('place') or answer.get('closest') or {}
            return frame_of.get(top.get('id'), -1)
        list(ThreadPoolExecutor(2).map(query, jpegs[:50]))  # warm-up, not counted
        # --perf: a call-graph profile of the server over the query pass alone (needs perf).
        perf = (subprocess.Popen(['perf', 'record', '-q', '-g', '-F', '2000', '-p', str(server.pid), '-o', args.perf])
                if args.perf else None)
        cpu, wall = cpu_seconds(server.pid), time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            top = list(pool.map(query, jpegs))
        wall, cpu = time.perf_counter() - wall, cpu_seconds(server.pid) - cpu
        if perf:
            perf.send_signal(2)
            perf.wait(timeout=60)
        server.terminate()
        server.wait(timeout=30)
        return top, cpu, wall, seed_s, train_s
    finally:
        shutil.rmtree(data, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--dataset', required=True)
    ap.add_argument('--places', type=int, default=10000)
    ap.add_argument('--train', default='summer,winter,dusk,fog')
    ap.add_argument('--query', default='autumn')
    ap.add_argument('--queries', type=int, default=1000)
    ap.add_argument('--tolerance', type=int, default=1)
    ap.add_argument('--nlist', type=int, default=256)
    ap.add_argument('--pq-m', type=int, default=60, help='sub-quantisers (must divide 3780)')
    ap.add_argument('--nprobe', type=int, default=16)
    ap.add_argument('--placerec', default='target/release/placerec')
    ap.add_argument('--no-placerec', action='store_true')
    ap.add_argument('--no-peer', action='store_true', help='skip the OpenCV/FAISS passes (placerec alone)')
    ap.add_argument('--perf', help='write a perf profile of the server over its query pass to this file')
    ap.add_argument('--json')
    args = ap.parse_args()
    train = args.train.split(',')
    report = {'args': vars(args), 'load_average_start': open('/proc/loadavg').read().split()[:3]}

    place_of_row = np.tile(np.arange(args.places), len(train))
    if not args.no_peer:
        t = time.perf_counter()
        rows = [describe_gray(cv2.imread(frame_path(args.dataset, c, p), cv2.IMREAD_GRAYSCALE))
                for c in train for p in range(args.places)]
        x = np.stack(rows)
        report['describe_templates_s'] = time.perf_counter() - t

        flat = faiss.IndexFlatIP(x.shape[1])
        flat.add(x)
        t = time.perf_counter()
        quantiser = faiss.IndexFlatIP(x.shape[1])
        ivfpq = faiss.IndexIVFPQ(quantiser, x.shape[1], args.nlist, args.pq_m, 8, faiss.METRIC_INNER_PRODUCT)
        faiss.omp_set_num_threads(2)
        ivfpq.train(x)
        ivfpq.add(x)
        faiss.omp_set_num_threads(1)
        ivfpq.nprobe = args.nprobe
        report['ivfpq_build_s'] = time.perf_counter() - t
        report['template_bytes'] = {'flat': int(x.nbytes), 'ivfpq_codes': int(x.shape[0] * args.pq_m)}

    rng = random.Random(1)
    truth = rng.sample(range(args.places), min(args.queries, args.places))
    jpegs = []
    for p in truth:
        big = cv2.resize(cv2.imread(frame_path(args.dataset, args.query, p)), (640, 480), interpolation=cv2.INTER_LINEAR)
        jpegs.append(cv2.imencode('.jpg', big, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    report['query_jpeg_bytes_mean'] = sum(map(len, jpegs)) / len(jpegs)

    def recall(top):
        rows_top = [int(place_of_row[r]) if r >= 0 else -1 for r in top]
        return sum(abs(a - b) <= args.tolerance for a, b in zip(rows_top, truth)) / len(truth)

    results = {}
    peers = () if args.no_peer else (('opencv+faiss-flat', flat), ('opencv+faiss-ivfpq', ivfpq))
    for name, index in peers:
        peer_pass(index, jpegs[:50], 1)  # warm-up
        top, cpu, _ = peer_pass(index, jpegs, 1)
        top2, cpu2, wall2 = peer_pass(index, jpegs, 2)
        results[name] = {'cpu_ms_per_query': 1e3 * cpu / len(jpegs), 'qps_concurrency_2': len(jpegs) / wall2,
                         'recall_at_1': recall(top), 'recall_at_1_concurrency_2': recall(top2)}
        print(name, json.dumps(results[name]))
    if not args.no_placerec:
        top, cpu, wall, seed_s, train_s = placerec_pass(args, train, args.places, jpegs)
        hits = sum(abs(a - b) <= args.tolerance for a, b in zip(top, truth)) / len(truth)
        results['placerec'] = {'cpu_ms_per_query': 1e3 * cpu / len(jpegs), 'qps_concurrency_2': len(jpegs) / wall,
                               'recall_at_1': hits, 'seed_http_s': seed_s, 'train_s': train_s}
        print('placerec', json.dumps(results['placerec']))
        for name, _ in peers:
            ratio = results['placerec']['qps_concurrency_2'] / results[name]['qps_concurrency_2']
            results['placerec'][f'qps_ratio_vs_{name}'] = ratio
            print(f'placerec q/s / {name} q/s = {ratio:.2f}')
    report['results'] = results
    report['load_average_end'] = open('/proc/loadavg').read().split()[:3]
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(report, f, indent=1)


if __name__ == '__main__':
    sys.exit(main())
